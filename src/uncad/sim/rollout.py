"""The closed-loop rollout: the planner drives its own plans through a scene of a real (or
procedural) log (``docs/metrics.md``, "Closed-loop"; scored by :mod:`uncad.metrics.closed_loop`).

One rollout, at the scene's 10 Hz::

    ego starts at the log's state at ``start_frame`` (1 s of logged history before it), or at a
                   perturbed start (:mod:`uncad.sim.perturb`: lateral offset, heading, speed)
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
        -> kinematic bicycle model (rear-axle reference, exact arc integration)  (uncad.sim.vehicle)
        agents      <- their logs (non-reactive), or, with ``reactive``, vehicles behind the ego
                       on their logged path slow down for it with IDM car-following  (uncad.sim.agents)

Positions are metres in the world frame of the scene unless a name says ``ego``; yaw in radians
counter-clockwise; the ego reference point is the log's (rear-axle) point and its footprint is
the metric one (4.084 x 1.85 m, centre 0.5 m ahead).
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field
from typing import Optional, Protocol, Sequence

import numpy as np
import torch

from ..batch import InputBatch
from ..errors import ConfigError, ContractError, DataError
from ..geometry import local_to_world, world_to_local, wrap_angle
from ..metrics.closed_loop import MetricConfig
from ..planner_output import PlannerOutput, planner_output
from ..scene import FUTURE_STEPS, HISTORY_STEPS, STEP_SECONDS, Scene, command_from_future
from .agents import ReactiveAgents, ReactiveConfig
from .perception import AGENT_CHANNEL_SECONDS, PerceptionConfig, SceneLayers, render_with_memory
from .perturb import PerturbationSpec, RolloutStart, perturb_start
from .vehicle import ControllerConfig, VehicleConfig, actuate, bicycle_step, forward_plan, tracking_command


@dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop run.

    seconds       simulate at most this long per scene (None: to the end of the log)
    start_frame   first simulated frame (None: the planner's history, 1 s = 10 frames)
    plan_interval seconds between plans (a whole number of frames)
    reactive      agents react to the ego (:class:`ReactiveConfig`); else they replay their logs
    metrics       how the run is scored (:mod:`uncad.metrics.closed_loop`); the simulator does not read it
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
    """``policy(inputs, contexts) -> PlannerOutput``: a batch of B inputs and B contexts (one per
    scene) in, one decision per scene out (ego frame at the plan time). Scripted policies fill
    ``traj`` only; :class:`PlannerPolicy` fills every field."""

    def __call__(self, inputs: InputBatch, contexts: Sequence[PolicyContext]) -> PlannerOutput: ...


class PlannerPolicy:
    """A :class:`uncad.model.families.Planner` (or anything with ``forward(InputBatch)`` and
    ``select(out, command)``): forward, then the planner's own selection (UCAS, CAS or the top
    score: its switches, changed by :func:`uncad.selection.apply_selection`)."""

    def __init__(self, planner: torch.nn.Module, device: str | torch.device = "cpu") -> None:
        self.planner = planner.eval().to(device)
        self.device = torch.device(device)

    def __call__(self, inputs: InputBatch, contexts: Sequence[PolicyContext]) -> PlannerOutput:
        return planner_output(self.planner, inputs.to(self.device))


class LogReplayPolicy:
    """Reference policy: the logged ego future (the expert), expressed from the simulated pose at
    the same log times; shows what the controller and the metrics make of the log itself."""

    def __init__(self, steps: int = FUTURE_STEPS, step_frames: int = 5) -> None:
        self.steps, self.step_frames = steps, step_frames

    def __call__(self, inputs: InputBatch, contexts: Sequence[PolicyContext]) -> PlannerOutput:
        futs = []
        for c in contexts:
            xy, n = c.scene.ego_xy, c.scene.num_frames
            idx = c.frame + self.step_frames * np.arange(1, self.steps + 1)
            # Past the end of the log, continue at the last logged velocity (the log does not stop there).
            last_v = (xy[-1] - xy[-2]) if n >= 2 else np.zeros(2)
            pts = xy[np.minimum(idx, n - 1)] + np.maximum(idx - (n - 1), 0)[:, None] * last_v
            futs.append(world_to_local(pts, c.pose[:2], float(c.pose[2])))
        return PlannerOutput(traj=np.stack(futs).astype(np.float32))


@dataclass(frozen=True)
class Rollout:
    """A simulated scene. K simulated frames (log frames ``frames``), A agents, P plans.

    frames      [K] log frame indices; ego [K, 4] (x, y, yaw, v) world; accel [K], steer [K]
                the acceleration (after the actuator lag) and steering applied *from* each frame
    agent_xy [A, K, 2], agent_yaw [A, K], agent_vel [A, K, 2], agent_valid [A, K]: agents as
                simulated (their logs when non-reactive)
    plan_frames [P] log frames of the plans; plans [P, T, 2] selected plans, world frame;
    commands [P]; steps: the PlannerOutput (batch of one) of every plan; snapshots: (plan index,
    PlannerOutput) pairs drawn in the pictures
    wall_seconds: this scene's share of the rollout's wall-clock time; dt: seconds per frame
    start: the perturbed start it ran from (None: the log's own start of the run config)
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
    start: Optional[RolloutStart] = None

    @property
    def seconds(self) -> float:
        """Simulated time (s)."""
        return float(len(self.frames) - 1) * self.dt

    @property
    def name(self) -> str:
        """The rollout's name across planners: its start's name, else the scene id."""
        return self.scene_id if self.start is None else self.start.name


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

    def __init__(self, scene: Scene, cfg: ClosedLoopConfig, f0: int, step_frames: int, start: Optional[RolloutStart] = None) -> None:
        n = scene.num_frames
        if start is not None:
            if start.scene_id != scene.metadata.scene_id:
                raise ContractError(f"simulate_many starts: expected a start of scene {scene.metadata.scene_id!r}, got {start.name!r}")
            f0 = start.start_frame
        self.start = start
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
        if start is not None:  # the logged past moved with the start; the steering (curvature) stays the logged one
            self.ego = perturb_start(self.ego, f0, start.perturbation)
        self.route, self.match = scene.ego_xy[f0:], 0
        self.plan_world, self.plan_made = None, f0
        self.plan_frames, self.plans, self.commands, self.steps = [], [], [], []
        self.wall = 0.0

    def _agent_boxes(self, g: int) -> np.ndarray:
        """World boxes ``[A, 5]`` of the agents as simulated at frame ``g`` (none before the log)."""
        sc = self.scene
        v = self.avalid[:, g] if g >= 0 else np.zeros(sc.num_agents, bool)
        return np.concatenate([self.axy[v, g], self.ayaw[v, g, None], sc.agent_size[v]], 1)

    def inputs(self, f: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Raster ``[C, H, W]``, ego history ``[H, 2]`` and command at frame ``f``, from the simulated state."""
        sc, cfg, pose = self.scene, self.cfg, self.ego[f, :3]
        boxes = [self._agent_boxes(f - int(round(sec / sc.dt))) for _, sec in AGENT_CHANNEL_SECONDS]
        # Temporal memory (PerceptionConfig.memory_seconds): the simulated ego's own past views.
        past = [
            (self.ego[g, :2], float(self.ego[g, 2]), self._agent_boxes(g))
            for g in (f - int(round(s / sc.dt)) for s in cfg.perception.memory_seconds)
            if g >= 0
        ]
        rng = _frame_rng(cfg.seed, sc.metadata.scene_id, f)
        raster = render_with_memory(self.layers, pose[:2], float(pose[2]), boxes, cfg.perception, rng, past)
        hist_idx = np.maximum(f - self.step_frames * np.arange(cfg.history_steps, 0, -1), 0)
        history = world_to_local(self.ego[hist_idx, :2], pose[:2], float(pose[2])).astype(np.float32)
        self.match = _expert_match(self.route, pose[:2], self.match)
        fi = self.match + self.step_frames * np.arange(1, cfg.future_steps + 1)
        fut = world_to_local(self.route[np.minimum(fi, len(self.route) - 1)], pose[:2], float(pose[2]))
        # Only route points that exist and lie ahead: an ego that overtook the end of the log (the
        # expert stopped, the ego did not) has no route left and gets STRAIGHT.
        fmask = (fi < len(self.route)) & (fut[:, 0] > 0.0)
        return raster, history, int(command_from_future(fut, fmask))

    def take_plan(self, f: int, traj_ego: np.ndarray, command: int, step: PlannerOutput) -> None:
        pose = self.ego[f, :3]
        traj_ego = np.asarray(traj_ego)
        if traj_ego.shape != (self.cfg.future_steps, 2) or not np.isfinite(traj_ego).all():
            raise ContractError(
                f"PlannerOutput.traj: expected finite [{self.cfg.future_steps}, 2] metres per scene, got shape {traj_ego.shape} (or NaN)"
            )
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
            scene_id=sc.metadata.scene_id,
            frames=np.arange(f0, f1 + 1),
            ego=self.ego[sl].copy(),
            accel=self.accel[sl].copy(),
            steer=self.steers[sl].copy(),
            agent_xy=self.axy[:, sl].copy(),
            agent_yaw=self.ayaw[:, sl].copy(),
            agent_vel=vel[:, sl].copy(),
            agent_valid=self.avalid[:, sl].copy(),
            plan_frames=np.array(self.plan_frames, dtype=np.int64),
            plans=np.array(self.plans).reshape(-1, self.cfg.future_steps, 2),
            commands=np.array(self.commands, dtype=np.int64),
            steps=list(self.steps),
            snapshots=[(int(i), self.steps[i]) for i in picks],
            wall_seconds=self.wall,
            dt=float(sc.dt),
            start=self.start,
        )


def _batch_step(step: PlannerOutput, i: int) -> PlannerOutput:
    """Entry ``i`` of a batched decision, kept as a batch of one."""
    return step.take([i])


def simulate_many(
    scenes: Sequence[Scene],
    policy: Policy,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    starts: Optional[Sequence[Optional[RolloutStart]]] = None,
) -> list[Rollout]:
    """Roll ``policy`` out through every scene in lockstep (see the module docstring): at each
    plan time the policy is called once on the batch of scenes still running, and the vehicle
    model and controller step all of them together. Deterministic for a given ``config.seed`` and
    set of scenes (a scene's perception noise depends only on the seed, the scene and the frame).

    ``starts`` (one per scene, a scene may appear several times): each rollout's start frame and
    perturbation (:class:`uncad.sim.perturb.RolloutStart`; None entries: the config's start); the
    rollouts then run in lockstep by time since their own start."""
    cfg = config
    if not scenes:
        return []
    starts = [None] * len(scenes) if starts is None else list(starts)
    if len(starts) != len(scenes):
        raise ContractError(f"simulate_many starts: expected one per scene ({len(scenes)}), got {len(starts)}")
    dts = {float(s.dt) for s in scenes}
    if len(dts) != 1:
        raise DataError(",".join(s.metadata.scene_id for s in scenes), "dt", "scenes of one frame rate in a batch", sorted(dts))
    dt = dts.pop()
    step_frames = int(round(cfg.plan_interval / dt))
    if step_frames < 1 or abs(step_frames * dt - cfg.plan_interval) > 1e-6:
        raise ConfigError(f"ClosedLoopConfig.plan_interval: expected a whole number of {dt:g} s frames, got {cfg.plan_interval}")
    f0 = default_start_frame(cfg, dt)
    sims = [_SceneSim(s, cfg, f0, step_frames, st) for s, st in zip(scenes, starts)]
    # Tick k is frame f0 + k of every rollout (its own f0).
    for k in range(max(s.f_end - s.f0 for s in sims)):
        live = [s for s in sims if s.f0 + k < s.f_end]
        tick = time.perf_counter()
        if k % step_frames == 0:
            made = [s.inputs(s.f0 + k) for s in live]
            inputs = InputBatch(
                raster=torch.from_numpy(np.stack([m[0] for m in made])),
                ego_history=torch.from_numpy(np.stack([m[1] for m in made])),
                command=torch.tensor([m[2] for m in made], dtype=torch.int64),
            )
            contexts = [PolicyContext(s.scene, s.f0 + k, s.ego[s.f0 + k, :3].copy(), float(s.ego[s.f0 + k, 3])) for s in live]
            step = policy(inputs, contexts)
            for i, (s, m) in enumerate(zip(live, made)):
                s.take_plan(s.f0 + k, step.traj[i], m[2], _batch_step(step, i))
        state = np.stack([s.ego[s.f0 + k] for s in live])
        elapsed = np.array([(s.f0 + k - s.plan_made) * dt for s in live])
        accel, steer = tracking_command(
            state,
            np.stack([s.plan_world for s in live]),
            cfg.plan_interval,
            elapsed,
            np.array([s.steer for s in live]),
            dt,
            cfg.vehicle,
            cfg.controller,
        )
        accel = actuate(np.array([s.accel[s.f0 + k - 1] if k > 0 else 0.0 for s in live]), accel, dt, cfg.vehicle)
        nxt = bicycle_step(state, accel, steer, dt, cfg.vehicle)
        share = (time.perf_counter() - tick) / len(live)
        for i, s in enumerate(live):
            t1 = time.perf_counter()
            f = s.f0 + k
            s.accel[f], s.steers[f], s.steer = accel[i], steer[i], float(steer[i])
            s.ego[f + 1] = nxt[i]
            s.advance_agents(f)
            s.wall += share + time.perf_counter() - t1
    return [s.result() for s in sims]


def default_start_frame(config: ClosedLoopConfig, dt: float) -> int:
    """The first simulated frame without a :class:`RolloutStart`: ``config.start_frame``, else
    the planner's history (``history_steps`` plan intervals, 1 s)."""
    return config.history_steps * int(round(config.plan_interval / dt)) if config.start_frame is None else config.start_frame


def benchmark_starts(
    scenes: Sequence[Scene], spec: PerturbationSpec, config: ClosedLoopConfig = ClosedLoopConfig()
) -> tuple[list[Scene], list[RolloutStart], list[str]]:
    """The rollouts of a perturbed-start benchmark: every scene repeated once per start of
    ``spec`` (:meth:`PerturbationSpec.starts_for`), the starts (for :func:`simulate_many`), and a
    line per start left out (too little log left; a perturbed footprint that overlaps an agent or
    leaves the road at the start). Depends on the scenes, the spec and ``config``'s default start
    only, so every planner gets the same list."""
    out_scenes, starts, left = [], [], []
    for scene in scenes:
        got, skipped = spec.starts_for(scene, default_start_frame(config, float(scene.dt)), config.metrics.offroad_tolerance)
        out_scenes += [scene] * len(got)
        starts += got
        left += skipped
    return out_scenes, starts, left


def simulate(scene: Scene, policy: Policy, config: ClosedLoopConfig = ClosedLoopConfig(), start: Optional[RolloutStart] = None) -> Rollout:
    """Roll ``policy`` out through one scene (:func:`simulate_many` with a batch of one), from
    ``start`` (a perturbed start) when given."""
    return simulate_many([scene], policy, config, [start])[0]


__all__ = [
    "ClosedLoopConfig",
    "PlannerOutput",
    "PolicyContext",
    "Policy",
    "PlannerPolicy",
    "LogReplayPolicy",
    "Rollout",
    "simulate",
    "simulate_many",
    "default_start_frame",
    "benchmark_starts",
]
