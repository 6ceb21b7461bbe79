"""Closed-loop evaluation: the planner drives its own plans through a scene of a real (or
procedural) log, and is scored in the style of nuPlan / NAVSIM (``docs/metrics.md``,
"Closed-loop").

One rollout, at the scene's 10 Hz::

    ego starts at the log's state at ``start_frame`` (1 s of logged history before it)
    every plan_interval (0.5 s):
        raster      <- the perception simulator rendered from the *simulated* ego pose, with the
                       (simulated) agent boxes of now, 0.5 s and 1.0 s ago
        ego_history <- the simulated past ego positions, in the simulated ego frame
        command     <- the nuScenes rule on the expert route: the logged ego path ahead of the
                       route point nearest the simulated ego, in the simulated ego frame (points
                       behind the simulated ego left out)
        plan        <- the policy (a planner: forward + its UCAS / CAS / top-score selection)
    every frame (10 Hz):
        pure pursuit (steering) + a speed law on the plan's timing (acceleration)
        -> kinematic bicycle model (rear-axle reference, exact arc integration)
        agents      <- their logs (non-reactive), or, with ``reactive``, vehicles behind the ego
                       on their logged path slow down for it with IDM car-following

Positions are metres in the world frame of the scene unless a name says ``ego``; yaw in radians
counter-clockwise; the ego reference point is the log's (rear-axle) point and its footprint is
the metric one (4.084 x 1.85 m, centre 0.5 m ahead).
"""

from __future__ import annotations

import argparse
import json
import math
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Protocol, Sequence

import numpy as np
import shapely
import torch

from .batch import InputBatch
from .checkpoint import load_registered_model, run_label
from .config import from_dict
from .data.splits import load_scenes
from .errors import ConfigError, ContractError, DataError
from .geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners, local_to_world, wrap_angle, world_to_local
from .metrics.planning import _sat_overlap as sat_overlap
from .scene import FUTURE_STEPS, HISTORY_STEPS, STEP_SECONDS, AgentClass, MapClass, Scene, command_from_future
from .sim.agents import IDMParams, ReactiveAgents, ReactiveConfig, idm_accel, idm_desired_gap
from .sim.perception import AGENT_CHANNEL_SECONDS, PerceptionConfig, SceneLayers, render_layers
from .sim.vehicle import ControllerConfig, VehicleConfig, actuate, bicycle_step, ego_footprint, forward_plan, tracking_command, world_to_local_batched

# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop run.

    seconds       simulate at most this long per scene (None: to the end of the log)
    start_frame   first simulated frame (None: the planner's history, 1 s = 10 frames)
    plan_interval seconds between plans (a whole number of frames)
    reactive      agents react to the ego (:class:`ReactiveConfig`); else they replay their logs
    seed          drives the perception degradations, per (seed, scene, frame)
    snapshots     plan steps drawn in the rollout picture
    """

    vehicle: VehicleConfig = VehicleConfig()
    controller: ControllerConfig = ControllerConfig()
    reactive: bool = False
    reactive_config: ReactiveConfig = ReactiveConfig()
    metrics: MetricConfig = MetricConfig()
    perception: PerceptionConfig = PerceptionConfig()
    seconds: Optional[float] = None
    start_frame: Optional[int] = None
    plan_interval: float = STEP_SECONDS
    future_steps: int = FUTURE_STEPS
    history_steps: int = HISTORY_STEPS
    seed: int = 0
    snapshots: int = 4

    def __post_init__(self) -> None:
        if self.seconds is not None and not self.seconds > 0:
            raise ConfigError(f"ClosedLoopConfig.seconds: expected None or > 0, got {self.seconds}")
        if self.start_frame is not None and self.start_frame < 0:
            raise ConfigError(f"ClosedLoopConfig.start_frame: expected None or >= 0, got {self.start_frame}")


# ----------------------------------------------------------------------------------------------
# Policies: what plans. A learned planner sees the InputBatch only.
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanStep:
    """One policy decision for a batch of B (ego frame at the plan time, metres).

    traj        [B, T, 2] the selected plan
    candidates  [B, N, T, 2] the candidates of the command (None for scripted policies)
    map_points / map_scale / map_scores  [B, M, P, 2] / [B, M, P, 2] or None / [B, M, 3]: the
                planner's map (None for scripted policies), drawn in the rollout pictures
    agent_boxes [B, A, 5] and agent_scores [B, A]: detected agents (None for scripted policies)
    overridden  [B] bool: the selection (UCAS / CAS) chose another plan than the top-scored one
    """

    traj: np.ndarray
    candidates: Optional[np.ndarray] = None
    map_points: Optional[np.ndarray] = None
    map_scale: Optional[np.ndarray] = None
    map_scores: Optional[np.ndarray] = None
    agent_boxes: Optional[np.ndarray] = None
    agent_scores: Optional[np.ndarray] = None
    overridden: Optional[np.ndarray] = None


@dataclass(frozen=True)
class PolicyContext:
    """What the simulator knows at a plan step. Learned planners must not use it; scripted
    reference policies (log replay, lane keeping in tests) read the world from it.

    scene; frame (the log frame of now); pose [3] (x, y, yaw) of the simulated ego, world frame;
    speed (m/s) of the simulated ego."""

    scene: Scene
    frame: int
    pose: np.ndarray
    speed: float


class Policy(Protocol):
    """``policy(inputs, contexts) -> PlanStep``: a batch of B inputs and B contexts (one per scene)."""

    def __call__(self, inputs: InputBatch, contexts: Sequence[PolicyContext]) -> PlanStep: ...


class PlannerPolicy:
    """A :class:`uncad.model.families.Planner` (or anything with ``forward(InputBatch)`` and
    ``select(out, command)``): forward, then the planner's own selection (UCAS, CAS or the top
    score, as its switches say)."""

    def __init__(self, planner: torch.nn.Module, device: str | torch.device = "cpu") -> None:
        self.planner = planner.eval().to(device)
        self.device = torch.device(device)

    @torch.no_grad()
    def __call__(self, inputs: InputBatch, contexts: Sequence[PolicyContext]) -> PlanStep:
        inputs = inputs.to(self.device)
        out = self.planner(inputs)
        sel = self.planner.select(out, inputs.command)
        cand, logits = out.plan.for_command(inputs.command)
        np_ = lambda t: t.detach().float().cpu().numpy()  # noqa: E731
        return PlanStep(
            traj=np_(sel.traj), candidates=np_(cand), map_points=np_(out.map.points),
            map_scale=None if out.map.scale is None else np_(out.map.scale), map_scores=np_(out.map.scores),
            agent_boxes=np_(out.agents.boxes), agent_scores=np_(out.agents.logits.sigmoid().amax(-1)),
            overridden=(sel.index != logits.argmax(-1)).cpu().numpy(),
        )


class LogReplayPolicy:
    """Reference policy: the logged ego future (the expert), expressed from the simulated pose at
    the same log times; shows what the controller and the metrics make of the log itself."""

    def __init__(self, steps: int = FUTURE_STEPS, step_frames: int = 5) -> None:
        self.steps, self.step_frames = steps, step_frames

    def __call__(self, inputs: InputBatch, contexts: Sequence[PolicyContext]) -> PlanStep:
        futs = []
        for c in contexts:
            xy, n = c.scene.ego_xy, c.scene.num_frames
            idx = c.frame + self.step_frames * np.arange(1, self.steps + 1)
            # Past the end of the log, continue at the last logged velocity (the log does not stop there).
            last_v = (xy[-1] - xy[-2]) if n >= 2 else np.zeros(2)
            pts = xy[np.minimum(idx, n - 1)] + np.maximum(idx - (n - 1), 0)[:, None] * last_v
            futs.append(world_to_local(pts, c.pose[:2], float(c.pose[2])))
        return PlanStep(traj=np.stack(futs).astype(np.float32))


# ----------------------------------------------------------------------------------------------
# The rollout
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rollout:
    """A simulated scene. K simulated frames (log frames ``frames``), A agents, P plans.

    frames      [K] log frame indices; ego [K, 4] (x, y, yaw, v) world; accel [K], steer [K]
                the acceleration (after the actuator lag) and steering applied *from* each frame
    agent_xy [A, K, 2], agent_yaw [A, K], agent_vel [A, K, 2], agent_valid [A, K]: agents as
                simulated (their logs when non-reactive)
    plan_frames [P] log frames of the plans; plans [P, T, 2] selected plans, world frame;
    commands [P]; steps: the PlanStep (batch of one) of every plan; snapshots: (plan index,
    PlanStep) pairs drawn in the pictures
    wall_seconds: this scene's share of the rollout's wall-clock time; dt: seconds per frame
    """

    scene_id: str
    frames: np.ndarray
    ego: np.ndarray
    accel: np.ndarray
    steer: np.ndarray
    agent_xy: np.ndarray
    agent_yaw: np.ndarray
    agent_vel: np.ndarray
    agent_valid: np.ndarray
    plan_frames: np.ndarray
    plans: np.ndarray
    commands: np.ndarray
    steps: list = field(default_factory=list)
    snapshots: list = field(default_factory=list)
    wall_seconds: float = 0.0
    dt: float = 0.1

    @property
    def seconds(self) -> float:
        """Simulated time (s)."""
        return float(len(self.frames) - 1) * self.dt


def _frame_rng(seed: int, scene_id: str, frame: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(scene_id.encode()), int(frame)])


def _log_speed(scene: Scene, f: int) -> float:
    g = min(f + 1, scene.num_frames - 1)
    h = max(g - 1, 0)
    return float(np.linalg.norm(scene.ego_xy[g] - scene.ego_xy[h]) / max(scene.timestamps[g] - scene.timestamps[h], 1e-6)) if g > h else 0.0


def _expert_match(route: np.ndarray, point: np.ndarray, start: int) -> int:
    """Index of the route point nearest ``point`` among indices >= ``start`` (monotone)."""
    d = np.linalg.norm(route[start:] - point, axis=-1)
    return start + int(d.argmin())


class _SceneSim:
    """The simulated state of one scene over its whole timeline (the log before the start frame)."""

    def __init__(self, scene: Scene, cfg: ClosedLoopConfig, f0: int, step_frames: int) -> None:
        n = scene.num_frames
        if f0 >= n - 1:
            raise DataError(scene.metadata.scene_id, "num_frames", f"more than start frame {f0} + 1 frames for a closed-loop rollout", n)
        self.scene, self.cfg, self.f0, self.step_frames = scene, cfg, f0, step_frames
        self.f_end = n - 1 if cfg.seconds is None else min(n - 1, f0 + int(round(cfg.seconds / scene.dt)))
        self.layers = SceneLayers.from_scene(scene)
        self.ego = np.zeros((n, 4))
        self.ego[:, :2], self.ego[:, 2] = scene.ego_xy, scene.ego_yaw
        self.ego[f0, 3] = _log_speed(scene, f0)
        self.axy, self.ayaw, self.avalid = scene.agent_xy.copy(), scene.agent_yaw.copy(), scene.agent_valid
        self.reactive = ReactiveAgents(scene, cfg.reactive_config) if cfg.reactive else None
        self.accel, self.steers = np.zeros(n), np.zeros(n)
        # Start with the steering that gives the logged yaw rate.
        yaw_rate = float(wrap_angle(scene.ego_yaw[f0 + 1] - scene.ego_yaw[f0]) / scene.dt)
        v = cfg.vehicle
        self.steer = float(np.clip(math.atan(v.wheelbase * yaw_rate / max(self.ego[f0, 3], 0.5)), -v.max_steer, v.max_steer))
        self.route, self.match = scene.ego_xy[f0:], 0
        self.plan_world, self.plan_made = None, f0
        self.plan_frames, self.plans, self.commands, self.steps = [], [], [], []
        self.wall = 0.0

    def inputs(self, f: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Raster ``[C, H, W]``, ego history ``[H, 2]`` and command at frame ``f``, from the simulated state."""
        sc, cfg, pose = self.scene, self.cfg, self.ego[f, :3]
        boxes = []
        for _, sec in AGENT_CHANNEL_SECONDS:
            g = f - int(round(sec / sc.dt))
            v = self.avalid[:, g] if g >= 0 else np.zeros(sc.num_agents, bool)
            boxes.append(np.concatenate([self.axy[v, g], self.ayaw[v, g, None], sc.agent_size[v]], 1))
        raster = render_layers(self.layers, pose[:2], float(pose[2]), boxes, cfg.perception, _frame_rng(cfg.seed, sc.metadata.scene_id, f))
        hist_idx = np.maximum(f - self.step_frames * np.arange(cfg.history_steps, 0, -1), 0)
        history = world_to_local(self.ego[hist_idx, :2], pose[:2], float(pose[2])).astype(np.float32)
        self.match = _expert_match(self.route, pose[:2], self.match)
        fi = self.match + self.step_frames * np.arange(1, cfg.future_steps + 1)
        fut = world_to_local(self.route[np.minimum(fi, len(self.route) - 1)], pose[:2], float(pose[2]))
        # Only route points that exist and lie ahead: an ego that overtook the end of the log (the
        # expert stopped, the ego did not) has no route left and gets STRAIGHT.
        fmask = (fi < len(self.route)) & (fut[:, 0] > 0.0)
        return raster, history, int(command_from_future(fut, fmask))

    def take_plan(self, f: int, traj_ego: np.ndarray, command: int, step: PlanStep) -> None:
        pose = self.ego[f, :3]
        traj_ego = np.asarray(traj_ego)
        if traj_ego.shape != (self.cfg.future_steps, 2) or not np.isfinite(traj_ego).all():
            raise ContractError(f"PlanStep.traj: expected finite [{self.cfg.future_steps}, 2] metres per scene, got shape {traj_ego.shape} (or NaN)")
        world = local_to_world(forward_plan(traj_ego, self.cfg.controller.reversal_cos), pose[:2], float(pose[2]))
        self.plan_world = np.concatenate([pose[None, :2], world], 0)
        self.plan_made = f
        self.plan_frames.append(f)
        self.plans.append(world)
        self.commands.append(command)
        self.steps.append(step)

    def advance_agents(self, f: int) -> None:
        if self.reactive is not None:
            p, y = self.reactive.step(self.scene, f, self.ego[f], self.scene.dt)
            self.axy[:, f + 1], self.ayaw[:, f + 1] = p, y

    def result(self) -> Rollout:
        sc, f0, f1 = self.scene, self.f0, self.f_end
        sl = slice(f0, f1 + 1)
        if self.reactive is not None:
            vel = np.zeros_like(self.axy)
            vel[:, 1:] = np.diff(self.axy, axis=1) / sc.dt
            vel[:, f0] = sc.agent_vel[:, f0]
        else:
            vel = sc.agent_vel
        picks = np.unique(np.linspace(0, len(self.steps) - 1, max(1, self.cfg.snapshots)).round().astype(int))
        return Rollout(
            scene_id=sc.metadata.scene_id, frames=np.arange(f0, f1 + 1), ego=self.ego[sl].copy(), accel=self.accel[sl].copy(),
            steer=self.steers[sl].copy(), agent_xy=self.axy[:, sl].copy(), agent_yaw=self.ayaw[:, sl].copy(), agent_vel=vel[:, sl].copy(),
            agent_valid=self.avalid[:, sl].copy(), plan_frames=np.array(self.plan_frames, dtype=np.int64),
            plans=np.array(self.plans).reshape(-1, self.cfg.future_steps, 2), commands=np.array(self.commands, dtype=np.int64),
            steps=list(self.steps), snapshots=[(int(i), self.steps[i]) for i in picks], wall_seconds=self.wall, dt=float(sc.dt),
        )


def _batch_step(step: PlanStep, i: int) -> PlanStep:
    """Entry ``i`` of a batched PlanStep, kept as a batch of one."""
    return PlanStep(**{k: (None if v is None else np.asarray(v)[i : i + 1]) for k, v in asdict(step).items()})


def simulate_many(scenes: Sequence[Scene], policy: Policy, config: ClosedLoopConfig = ClosedLoopConfig()) -> list[Rollout]:
    """Roll ``policy`` out through every scene in lockstep (see the module docstring): at each
    plan time the policy is called once on the batch of scenes still running, and the vehicle
    model and controller step all of them together. Deterministic for a given ``config.seed`` and
    set of scenes (a scene's perception noise depends only on the seed, the scene and the frame)."""
    cfg = config
    if not scenes:
        return []
    dts = {float(s.dt) for s in scenes}
    if len(dts) != 1:
        raise DataError(",".join(s.metadata.scene_id for s in scenes), "dt", "scenes of one frame rate in a batch", sorted(dts))
    dt = dts.pop()
    step_frames = int(round(cfg.plan_interval / dt))
    if step_frames < 1 or abs(step_frames * dt - cfg.plan_interval) > 1e-6:
        raise ConfigError(f"ClosedLoopConfig.plan_interval: expected a whole number of {dt:g} s frames, got {cfg.plan_interval}")
    f0 = cfg.history_steps * step_frames if cfg.start_frame is None else cfg.start_frame
    sims = [_SceneSim(s, cfg, f0, step_frames) for s in scenes]
    for f in range(f0, max(s.f_end for s in sims)):
        live = [s for s in sims if f < s.f_end]
        tick = time.perf_counter()
        if (f - f0) % step_frames == 0:
            made = [s.inputs(f) for s in live]
            inputs = InputBatch(
                raster=torch.from_numpy(np.stack([m[0] for m in made])), ego_history=torch.from_numpy(np.stack([m[1] for m in made])),
                command=torch.tensor([m[2] for m in made], dtype=torch.int64),
            )
            contexts = [PolicyContext(s.scene, f, s.ego[f, :3].copy(), float(s.ego[f, 3])) for s in live]
            step = policy(inputs, contexts)
            for i, (s, m) in enumerate(zip(live, made)):
                s.take_plan(f, step.traj[i], m[2], _batch_step(step, i))
        state = np.stack([s.ego[f] for s in live])
        elapsed = np.array([(f - s.plan_made) * dt for s in live])
        accel, steer = tracking_command(state, np.stack([s.plan_world for s in live]), cfg.plan_interval, elapsed,
                                        np.array([s.steer for s in live]), dt, cfg.vehicle, cfg.controller)
        accel = actuate(np.array([s.accel[f - 1] if f > f0 else 0.0 for s in live]), accel, dt, cfg.vehicle)
        nxt = bicycle_step(state, accel, steer, dt, cfg.vehicle)
        share = (time.perf_counter() - tick) / len(live)
        for i, s in enumerate(live):
            t1 = time.perf_counter()
            s.accel[f], s.steers[f], s.steer = accel[i], steer[i], float(steer[i])
            s.ego[f + 1] = nxt[i]
            s.advance_agents(f)
            s.wall += share + time.perf_counter() - t1
    return [s.result() for s in sims]


def simulate(scene: Scene, policy: Policy, config: ClosedLoopConfig = ClosedLoopConfig()) -> Rollout:
    """Roll ``policy`` out through one scene (:func:`simulate_many` with a batch of one)."""
    return simulate_many([scene], policy, config)[0]


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

METRIC_COLUMNS = (
    "score", "no_at_fault_collision", "drivable_compliance", "progress", "ttc_ok", "comfort_ok",
    "collisions", "at_fault_collisions", "offroad_seconds", "offroad_metres", "ttc_violation_seconds",
    "max_lon_accel", "min_lon_accel", "max_abs_lon_jerk", "max_abs_yaw_rate", "max_abs_lat_accel", "distance", "seconds",
)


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


def scene_metrics(scene: Scene, rollout: Rollout, cfg: MetricConfig = MetricConfig(), vehicle: VehicleConfig = VehicleConfig()) -> dict:
    """Closed-loop metrics of one rollout (``docs/metrics.md``, "Closed-loop"). Returns a dict
    with the :data:`METRIC_COLUMNS` and ``events`` (frame, agent, at_fault) of each collision."""
    dt = float(scene.dt)
    ego = rollout.ego
    k = len(ego)
    corners = ego_footprint(ego)
    centre = corners.mean(1)
    boxes = np.concatenate([rollout.agent_xy, rollout.agent_yaw[..., None], np.broadcast_to(scene.agent_size[:, None], rollout.agent_xy.shape)], -1)
    hit = _overlaps(corners, centre, boxes, rollout.agent_valid)  # [A, K]

    # Collisions: one event per agent, at its first contact frame.
    speed = ego[:, 3]
    logged_speed = np.where(scene.agent_valid, np.linalg.norm(scene.agent_vel, axis=-1), 0.0).max(1) if scene.num_agents else np.zeros(0)
    static = logged_speed <= cfg.static_speed
    events = []
    rear_x = EGO_CENTER_OFFSET - 0.5 * EGO_LENGTH
    for a in np.flatnonzero(hit.any(1)):
        j = int(np.argmax(hit[a]))
        rel = world_to_local(rollout.agent_xy[a, j], ego[j, :2], float(ego[j, 2]))
        rear = rel[0] < rear_x
        at_fault = bool(speed[j] >= cfg.stopped_speed and not rear)
        events.append(dict(frame=int(rollout.frames[j]), agent=scene.agent_ids[a], cls=AgentClass(int(scene.agent_cls[a])).name,
                           at_fault=at_fault, static=bool(static[a])))
    fault = [e for e in events if e["at_fault"]]
    if not fault:
        nc = 1.0
    elif all(e["static"] for e in fault):
        nc = cfg.static_multiplier
    else:
        nc = 0.0

    # Drivable area: corners further than the tolerance outside it.
    step = np.concatenate([[0.0], np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1)])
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

    # Progress along the expert route (the logged ego path from the start frame to the log end).
    route = shapely.LineString(scene.ego_xy[rollout.frames[0]:]) if scene.num_frames - rollout.frames[0] >= 2 else None
    if route is not None and route.length > 0:
        expert = float(route.project(shapely.Point(scene.ego_xy[rollout.frames[-1]])))
        done = float(route.project(shapely.Point(ego[-1, :2])))
        progress = 1.0 if expert < cfg.progress_min_distance else float(np.clip(done / expert, 0.0, 1.0))
    else:
        progress = 1.0

    # Time to collision: every object keeps its speed and turn rate (the ego its steering, an agent
    # its yaw rate), so a car following a curve is not projected across it; moving ego only,
    # agents behind it or already in contact left out.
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
    fboxes = np.concatenate([axy_f, ayaw_f[..., None], np.broadcast_to(boxes[:, :, None, 3:], axy_f.shape[:3] + (2,))], -1)
    rel_x = ((rollout.agent_xy - ego[None, :, :2]) * heading[None]).sum(-1)  # [A, K] along the ego heading
    ttc_valid = rollout.agent_valid & ~hit & (rel_x >= rear_x) & (speed[None] >= cfg.stopped_speed)
    ttc_hit = _overlaps(ego_fc, ego_fc.mean(-2), fboxes, np.broadcast_to(ttc_valid[..., None], axy_f.shape[:3]))
    ttc_frames = ttc_hit.any((0, 2))
    ttc_ok = 0.0 if ttc_frames.any() else 1.0

    # Comfort on smoothed signals.
    yaw = np.unwrap(ego[:, 2])
    lon_acc = _smooth_derivative(speed, dt, 1, cfg.smooth_window)
    jerk = _smooth_derivative(speed, dt, 2, cfg.smooth_window)
    yaw_rate = _smooth_derivative(yaw, dt, 1, cfg.smooth_window)
    yaw_acc = _smooth_derivative(yaw, dt, 2, cfg.smooth_window)
    lat_acc = speed * yaw_rate
    comfort = float(
        lon_acc.max(initial=0) <= cfg.max_lon_accel and lon_acc.min(initial=0) >= cfg.min_lon_accel and np.abs(lat_acc).max(initial=0) <= cfg.max_lat_accel
        and np.abs(yaw_rate).max(initial=0) <= cfg.max_yaw_rate and np.abs(yaw_acc).max(initial=0) <= cfg.max_yaw_accel and np.abs(jerk).max(initial=0) <= cfg.max_lon_jerk
    )

    w = (cfg.weight_progress, cfg.weight_ttc, cfg.weight_comfort)
    dac_term = 1.0 if math.isnan(dac) else dac
    score = nc * dac_term * (w[0] * progress + w[1] * ttc_ok + w[2] * comfort) / sum(w)
    return dict(
        scene_id=rollout.scene_id, score=score, no_at_fault_collision=nc, drivable_compliance=dac, progress=progress, ttc_ok=ttc_ok, comfort_ok=comfort,
        collisions=len(events), at_fault_collisions=len(fault), offroad_seconds=float(off.sum() * dt), offroad_metres=float(step[off].sum()),
        ttc_violation_seconds=float(ttc_frames.sum() * dt), max_lon_accel=float(lon_acc.max(initial=0)), min_lon_accel=float(lon_acc.min(initial=0)),
        max_abs_lon_jerk=float(np.abs(jerk).max(initial=0)), max_abs_yaw_rate=float(np.abs(yaw_rate).max(initial=0)),
        max_abs_lat_accel=float(np.abs(lat_acc).max(initial=0)), distance=float(step.sum()), seconds=rollout.seconds, events=events,
        offroad_frames=rollout.frames[off].tolist(), ttc_frames=rollout.frames[ttc_frames].tolist(),
    )


def aggregate(rows: Sequence[dict]) -> dict:
    """Mean of every metric column over scenes, and of ``override_rate`` when the rows have it
    (NaN or None entries, e.g. no drivable area, skipped)."""
    out = {}
    extra = ("override_rate",) if rows and all("override_rate" in r for r in rows) else ()
    for c in METRIC_COLUMNS + extra:
        vals = np.array([np.nan if r[c] is None else r[c] for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[c] = float(vals.mean()) if len(vals) else None
    out["scenes"] = len(rows)
    return out


# ----------------------------------------------------------------------------------------------
# Pictures
# ----------------------------------------------------------------------------------------------


def rollout_figure(scene: Scene, rollout: Rollout, path: str | Path, title: str = "", score_min: float = 0.4) -> Path:
    """A picture strip of one rollout: a world-frame overview (drivable area, expert route, the
    simulated path coloured by speed, collisions and off-road frames marked) and one ego-frame
    panel per snapshot (the planner's map with its Laplace ellipses, detected agents, the
    candidates, the selected plan, the path actually driven over the next 3 s and the expert
    route). Saved as PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    from .viz import MAP_COLORS, draw_boxes, draw_drivable, draw_ego, draw_map, draw_trajectory, setup_bev_axes

    snaps = rollout.snapshots
    fig, axes = plt.subplots(1, 1 + len(snaps), figsize=(3.4 * (2 + len(snaps)), 5.6), squeeze=False, gridspec_kw=dict(width_ratios=[2.0] + [1.0] * len(snaps)))
    ax = axes[0, 0]
    ego = rollout.ego
    lo, hi = ego[:, :2].min(0) - 25, ego[:, :2].max(0) + 25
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
            ax.add_patch(PathPatch(MPath(np.concatenate(rings)[:, :2], codes), facecolor="#e8e8e8", edgecolor="#bbbbbb", lw=0.5, zorder=0))
    ax.plot(*scene.ego_xy[rollout.frames[0]:].T, color="#7f7f7f", ls="--", lw=1.5, label="expert (log)", zorder=2)
    sc = ax.scatter(ego[:, 0], ego[:, 1], c=ego[:, 3], s=4, cmap="viridis", zorder=3, label="simulated")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="speed (m/s)")
    m = scene_metrics(scene, rollout)
    for e in m["events"]:
        j = int(e["frame"] - rollout.frames[0])
        ax.plot(*ego[j, :2], marker="x", color="red" if e["at_fault"] else "orange", ms=9, mew=2, zorder=5)
    offj = np.asarray(m["offroad_frames"], dtype=int) - rollout.frames[0]
    if len(offj):
        ax.scatter(ego[offj, 0], ego[offj, 1], s=10, color="#d62728", zorder=4, label="off-road")
    ax.set_aspect("equal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.legend(fontsize=6, loc="best")
    ax.set_title(f"{title}\nscore {m['score']:.2f} progress {m['progress']:.2f} off-road {m['offroad_seconds']:.1f}s", fontsize=7)
    ax.tick_params(labelsize=6)

    for ax, (pi, step) in zip(axes[0, 1:], snaps):
        f = int(rollout.plan_frames[pi])
        j = f - int(rollout.frames[0])
        pose = ego[j, :3]
        to_ego = lambda p: world_to_local(p, pose[:2], float(pose[2]))  # noqa: E731
        setup_bev_axes(ax, title=f"t = {(f - rollout.frames[0]) * scene.dt:.1f} s, command {['RIGHT', 'LEFT', 'STRAIGHT'][int(rollout.commands[pi])]}")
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
                        ax.add_patch(Ellipse((py, px), 2 * by, 2 * bx, fill=False, ec=MAP_COLORS[MapClass(int(cls[mi]))], lw=0.4, alpha=0.6))
        if step.agent_boxes is not None:
            good = step.agent_scores[0] >= score_min
            draw_boxes(ax, step.agent_boxes[0][good], color="#17becf", fill_alpha=0.25)
        v = rollout.agent_valid[:, j]
        if v.any():
            local = to_ego(rollout.agent_xy[v, j])
            draw_boxes(ax, np.concatenate([local, wrap_angle(rollout.agent_yaw[v, j] - pose[2])[:, None], scene.agent_size[v]], 1), scene.agent_cls[v])
        if step.candidates is not None:
            for cand in step.candidates[0]:
                draw_trajectory(ax, cand, color="#1f77b4", lw=0.7, alpha=0.6, markersize=1)
        draw_trajectory(ax, to_ego(scene.ego_xy[f : f + 31]), color="#7f7f7f", ls="--", marker=None, lw=1.5)
        draw_trajectory(ax, to_ego(ego[j : j + 31, :2]), color="#2ca02c", marker=None, lw=2.0)
        draw_trajectory(ax, step.traj[0], color="#d62728", lw=1.6)
        draw_ego(ax, color="#2ca02c")
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# Running a split and the CLI
# ----------------------------------------------------------------------------------------------


def evaluate_closed_loop(
    scenes: Sequence[Scene], policy: Policy, config: ClosedLoopConfig = ClosedLoopConfig(), figures: Optional[Path] = None, title: str = ""
) -> dict:
    """Roll ``policy`` out through every scene. Returns ``{"scenes": [per-scene metrics],
    "aggregate": means, "config": the resolved config, "sim_seconds", "wall_seconds"}``; with
    ``figures`` a picture strip per scene is written there."""
    rows, sim_s, wall_s = [], 0.0, 0.0
    t0 = time.perf_counter()
    rolls = simulate_many(scenes, policy, config)
    wall_s = time.perf_counter() - t0
    for scene, roll in zip(scenes, rolls):
        row = scene_metrics(scene, roll, config.metrics, config.vehicle)
        row["plans"] = int(len(roll.plan_frames))
        row["commands"] = np.bincount(roll.commands, minlength=3).tolist()
        row["override_rate"] = _override_rate(roll)
        rows.append(row)
        sim_s += roll.seconds
        if figures is not None:
            rollout_figure(scene, roll, Path(figures) / f"{_safe(scene.metadata.scene_id)}.png", title=f"{title} {scene.metadata.scene_id}".strip())
    return dict(scenes=rows, aggregate=aggregate(rows), config=json.loads(json.dumps(asdict(config), default=str)), sim_seconds=sim_s, wall_seconds=wall_s)


def _override_rate(roll: Rollout) -> Optional[float]:
    """Share of plan steps where the selection overrode the top-scored plan (None: no record)."""
    flags = [bool(st.overridden[0]) for st in roll.steps if st.overridden is not None]
    return float(np.mean(flags)) if flags else None


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def report_markdown(report: dict, title: str) -> str:
    """The per-scene table and the aggregate row as markdown."""
    cols = ("score", "no_at_fault_collision", "drivable_compliance", "progress", "ttc_ok", "comfort_ok", "at_fault_collisions", "offroad_seconds", "offroad_metres", "distance", "override_rate")
    heads = ("score", "NC", "DAC", "EP", "TTC", "C", "at-fault", "off-road s", "off-road m", "driven m", "overridden")

    def fmt(v):
        return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else (f"{v:.2f}" if isinstance(v, float) else str(v))

    lines = [f"# {title}", "", "| scene | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
    for r in report["scenes"]:
        lines.append(f"| {r['scene_id']} | " + " | ".join(fmt(r[c]) for c in cols) + " |")
    agg = report["aggregate"]
    lines.append("| **mean** | " + " | ".join(fmt(agg[c]) for c in cols) + " |")
    rt = report["sim_seconds"] / max(report["wall_seconds"], 1e-9)
    lines += ["", f"{agg['scenes']} scenes, {report['sim_seconds']:.1f} s simulated in {report['wall_seconds']:.1f} s ({rt:.1f}x real time)."]
    return "\n".join(lines) + "\n"


def _perception_from_state(state: dict) -> PerceptionConfig:
    """The perception config the checkpoint was trained with (its run config), else the default."""
    data = (state.get("config") or {}).get("data") or {}
    return from_dict(PerceptionConfig, data.get("perception") or {}, "checkpoint config data.perception")


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    if args.checkpoint == "log-replay":
        policy, perception, name = LogReplayPolicy(), PerceptionConfig(), "log replay (expert)"
    else:
        overrides = {} if args.selection == "own" else dict(ucas=args.selection == "ucas", cas=args.selection == "cas")
        model, state = load_registered_model(args.checkpoint, **overrides)
        name = run_label(state) + ("" if args.selection == "own" else f" (selection: {args.selection})")
        policy, perception = PlannerPolicy(model), _perception_from_state(state)
    cfg = ClosedLoopConfig(reactive=args.reactive, seconds=args.seconds, seed=args.seed, perception=perception)
    scenes = load_scenes(args.data)
    if args.limit > 0:
        scenes = scenes[: args.limit]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = evaluate_closed_loop(scenes, policy, cfg, figures=None if args.no_figures else out / "rollouts", title=name)
    report.update(checkpoint=str(args.checkpoint), model=name, data=args.data)
    title = f"Closed loop: {name} on {args.data} ({'reactive' if args.reactive else 'non-reactive'} agents)"
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    md = report_markdown(report, title)
    (out / "report.md").write_text(md)
    print(md)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "closed-loop",
        help="drive a planner through scenes in closed loop and score it (nuPlan/NAVSIM style)",
        description="Closed-loop evaluation: the planner drives its own plans (kinematic bicycle + tracking controller at 10 Hz, "
        "replanning every 0.5 s from perception rendered at the simulated pose); writes report.json, report.md and one picture strip per scene.",
    )
    p.add_argument("checkpoint", help="checkpoint folder (or run folder), or 'log-replay' for the expert reference")
    p.add_argument("--data", required=True, help="scenes: real-train | real-val | procedural:N:SEED | procedural-sharp:N:SEED | a path")
    p.add_argument("--reactive", action="store_true", help="vehicles behind the ego on their path keep distance (IDM) instead of replaying their logs")
    p.add_argument("--out", default="runs/closed_loop", help="output folder (default runs/closed_loop)")
    p.add_argument("--seconds", type=float, default=None, help="simulate at most this many seconds per scene (default: the whole log)")
    p.add_argument("--selection", choices=("own", "top", "cas", "ucas"), default="own",
                   help="plan selection: the checkpoint's own (default), the top score, agent-only CAS or UCAS (needs a MUE model); same weights")
    p.add_argument("--seed", type=int, default=0, help="perception degradation seed")
    p.add_argument("--limit", type=int, default=0, help="only the first N scenes (0 = all)")
    # One thread: a batch of a few scenes is too small to split, and on a busy 2-core machine a
    # second thread spins more than it computes (benchmarks/RESULTS.md, "Closed loop").
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-figures", action="store_true", help="skip the rollout pictures")
    p.set_defaults(func=_cmd)


__all__ = [
    "VehicleConfig", "ControllerConfig", "ReactiveConfig", "MetricConfig", "ClosedLoopConfig", "IDMParams", "world_to_local_batched",
    "bicycle_step", "actuate", "forward_plan", "tracking_command", "idm_accel", "idm_desired_gap", "PlanStep", "PolicyContext", "Policy", "PlannerPolicy", "LogReplayPolicy",
    "Rollout", "simulate", "simulate_many", "scene_metrics", "aggregate", "ego_footprint", "rollout_figure", "evaluate_closed_loop", "report_markdown",
    "METRIC_COLUMNS", "register",
]
