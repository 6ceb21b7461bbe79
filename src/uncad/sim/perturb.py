"""Perturbed starts of closed-loop rollouts (issue #13; ``docs/closed_loop.md``).

A log gives one unperturbed rollout; moving the ego off its logged start state gives many, each
forcing the planner to recover, as nuPlan's and Waymax's closed-loop evaluations perturb their
initial states. One rollout start is::

    start frame f0   the first simulated frame (a start time of the log, ``start``)
    lateral_m        metres to the left (+) / right (-) of the logged pose at f0, across its heading
    heading_deg      degrees added to the logged yaw at f0, counter-clockwise (+ turns left)
    speed_scale      the logged speed at f0 times this

:func:`perturb_start` moves the whole logged past with the start (a rigid motion about the logged
start pose, the past path scaled by ``speed_scale`` about it), so the planner's 1 s of history is
the history of a car that really drove into the perturbed state at the perturbed speed, not a
jump. The steering angle at f0 stays the logged one (the same curvature); the expert route, the
other agents and the perception noise stay the log's.

A :class:`PerturbationSpec` (the ``uncad closed-loop --perturb`` benchmark spec, parsed by
:func:`parse_perturbation`) turns a scene into its :class:`RolloutStart` list, which depends only
on the spec and the scene (never on the planner), so two planners run on one spec get the same
starts under the same names, pairable rollout by rollout.

World frame, metres, radians inside; degrees only in ``heading_deg`` and the spec.
"""

from __future__ import annotations

import itertools
import math
import zlib
from dataclasses import dataclass, replace
from typing import Optional, Sequence

import numpy as np

from ..errors import ConfigError
from ..geometry import box_corners
from ..metrics.planning import _sat_overlap as sat_overlap
from ..scene import Scene
from .vehicle import ego_footprint

# Accepted ranges: (low, high, what the value is). Beyond them a start is no longer a recoverable
# perturbation of a lane-keeping state (3 m is most of a lane; 30 degrees a sharp swerve).
LATERAL_RANGE = (-3.0, 3.0, "metres")
HEADING_RANGE = (-30.0, 30.0, "degrees")
SPEED_RANGE = (0.0, 2.0, "a speed scale")
START_RANGE = (0.0, 3600.0, "seconds of log")
SECONDS_RANGE = (0.5, 3600.0, "seconds")
# A start with less log than this after it is left out (and listed).
MIN_ROLLOUT_SECONDS = 2.0
DESIGNS = ("grid", "axes", "draws")


def _fmt(v: float) -> str:
    return f"{v:g}"


def _check_range(where: str, v, rng: tuple) -> float:
    lo, hi, what = rng
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi
    if not ok:
        raise ConfigError(f"{where}: expected {what} in [{_fmt(lo)}, {_fmt(hi)}], got {v!r}")
    return float(v)


@dataclass(frozen=True)
class StartPerturbation:
    """How the ego's state at the rollout's first frame differs from the log's.

    lateral_m    metres to the left of the logged start pose (perpendicular to its heading); < 0: right
    heading_deg  degrees added to the logged yaw (counter-clockwise, + = to the left)
    speed_scale  the logged speed is multiplied by this (0: a standing start)
    """

    lateral_m: float = 0.0
    heading_deg: float = 0.0
    speed_scale: float = 1.0

    def __post_init__(self) -> None:
        _check_range("StartPerturbation.lateral_m", self.lateral_m, LATERAL_RANGE)
        _check_range("StartPerturbation.heading_deg", self.heading_deg, HEADING_RANGE)
        _check_range("StartPerturbation.speed_scale", self.speed_scale, SPEED_RANGE)

    @property
    def is_zero(self) -> bool:
        """The logged start itself."""
        return self.lateral_m == 0.0 and self.heading_deg == 0.0 and self.speed_scale == 1.0

    @property
    def label(self) -> str:
        """``lat+1.00_hdg-5.00_spd0.80``: metres left, degrees left, speed scale (2 decimals)."""
        return f"lat{self.lateral_m:+.2f}_hdg{self.heading_deg:+.2f}_spd{self.speed_scale:.2f}"

    def record(self) -> dict:
        return dict(lateral_m=self.lateral_m, heading_deg=self.heading_deg, speed_scale=self.speed_scale)


def perturb_start(ego: np.ndarray, f0: int, p: StartPerturbation) -> np.ndarray:
    """The ego states ``[N, 4]`` (x, y, yaw, v; world) with frames ``0 .. f0`` moved to the
    perturbed start (a new array; frames after ``f0`` are copied unchanged, the simulator
    overwrites them).

    With ``(x0, y0, yaw0)`` the logged pose at ``f0``, ``n = (-sin yaw0, cos yaw0)`` its left
    normal and ``R`` the rotation by ``heading_deg``, every past position ``q`` becomes
    ``(x0, y0) + lateral_m * n + R (speed_scale * (q - (x0, y0)))`` and its yaw gains
    ``heading_deg``; the speed at ``f0`` is scaled. The zero perturbation returns an exact copy."""
    out = np.array(ego, dtype=np.float64, copy=True)
    if p.is_zero:
        return out
    x0, y0, yaw0 = out[f0, 0], out[f0, 1], out[f0, 2]
    h = math.radians(p.heading_deg)
    c, s = math.cos(h), math.sin(h)
    d = p.speed_scale * (out[: f0 + 1, :2] - np.array([x0, y0]))
    rot = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], -1)
    out[: f0 + 1, :2] = np.array([x0 - p.lateral_m * math.sin(yaw0), y0 + p.lateral_m * math.cos(yaw0)]) + rot
    out[: f0 + 1, 2] = out[: f0 + 1, 2] + h
    out[f0, 3] = out[f0, 3] * p.speed_scale
    return out


@dataclass(frozen=True)
class RolloutStart:
    """One rollout of a benchmark: a scene, its first simulated frame and the perturbation there.

    ``draw`` is the draw index of a ``design=draws`` spec (None otherwise); ``start_s`` the start
    time in seconds of log. ``name`` identifies the rollout across planners."""

    scene_id: str
    start_frame: int
    perturbation: StartPerturbation = StartPerturbation()
    start_s: float = 0.0
    draw: Optional[int] = None

    @property
    def name(self) -> str:
        """``<scene_id>@t<start s>_[d<draw>_]<perturbation label>``, e.g. ``scene-0655@t1.0_lat+1.00_hdg+0.00_spd1.00``."""
        draw = "" if self.draw is None else f"d{self.draw:02d}_"
        return f"{self.scene_id}@t{self.start_s:.1f}_{draw}{self.perturbation.label}"

    def record(self) -> dict:
        return dict(rollout=self.name, start_s=self.start_s, start_frame=self.start_frame, draw=self.draw, **self.perturbation.record())


def start_conflict(scene: Scene, start: RolloutStart, offroad_tolerance: float = 0.3) -> Optional[str]:
    """Why a perturbed start is no start to recover from, or None: its footprint at the start
    frame overlaps an agent box the logged footprint does not overlap, or has a corner more than
    ``offroad_tolerance`` metres outside the drivable area where the logged one has none (the
    metrics' off-road rule). The logged start itself is never refused."""
    if start.perturbation.is_zero:
        return None
    f0 = start.start_frame
    logged = np.array([[*scene.ego_xy[f0], scene.ego_yaw[f0], 0.0]])
    moved = perturb_start(logged, 0, start.perturbation)
    fp = ego_footprint(np.concatenate([logged, moved]))  # [2, 4, 2]: logged, perturbed
    valid = np.flatnonzero(scene.agent_valid[:, f0]) if scene.num_agents else np.zeros(0, np.int64)
    if len(valid):
        a = scene.agent_xy[valid, f0]
        boxes = box_corners(a[:, 0], a[:, 1], scene.agent_yaw[valid, f0], scene.agent_size[valid, 0], scene.agent_size[valid, 1])
        hit = sat_overlap(np.broadcast_to(fp[:, None], (2, len(valid), 4, 2)), np.broadcast_to(boxes[None], (2, len(valid), 4, 2)))
        new = np.flatnonzero(hit[1] & ~hit[0])
        if len(new):
            return f"the perturbed footprint overlaps agent {scene.agent_ids[valid[new[0]]]} at the start"
    if scene.drivable is not None:
        import shapely

        flat = fp.reshape(-1, 2)
        dist = shapely.distance(scene.drivable, shapely.points(flat)).reshape(2, 4)
        if (dist[1] > offroad_tolerance).any() and not (dist[0] > offroad_tolerance).any():
            return "the perturbed footprint starts off-road"
    return None


@dataclass(frozen=True)
class PerturbationSpec:
    """A perturbed-start benchmark: which starts every scene gets.

    lateral / heading / speed  values (metres, degrees, scales) of each perturbation axis
    design   ``grid``: every combination of the three lists; ``axes``: the logged start plus each
             non-zero value of one axis at a time (the others at zero); ``draws``: ``draws``
             seeded draws per start time, each axis uniform between the least and the largest
             of its values, rounded to 0.01
    starts   start times, seconds of log (None: the simulator's default start frame, 1 s)
    seconds  rollout length (s) the spec fixes (None: the command's ``--seconds``)
    seed     the draws' seed; a draw depends on (seed, scene id, start frame) only
    name     the preset this spec came from ("" if none)
    """

    lateral: tuple = (0.0,)
    heading: tuple = (0.0,)
    speed: tuple = (1.0,)
    design: str = "grid"
    draws: int = 0
    starts: Optional[tuple] = None
    seconds: Optional[float] = None
    seed: int = 0
    name: str = ""

    def __post_init__(self) -> None:
        for key, rng in (("lateral", LATERAL_RANGE), ("heading", HEADING_RANGE), ("speed", SPEED_RANGE), ("start", START_RANGE)):
            vals = self.starts if key == "start" else getattr(self, key)
            if vals is None:
                continue
            if not vals:
                raise ConfigError(f"--perturb: {key}: expected at least one value, got none")
            for v in vals:
                _check_range(f"--perturb: {key}", v, rng)
            if len(set(vals)) != len(vals):
                raise ConfigError(f"--perturb: {key}: expected distinct values, got {','.join(_fmt(v) for v in vals)}")
        if self.design not in DESIGNS:
            raise ConfigError(f"--perturb: design: expected one of {', '.join(DESIGNS)}, got {self.design!r}")
        if (self.design == "draws") != (self.draws > 0):
            raise ConfigError(
                f"--perturb: draws: expected a count >= 1 exactly when design=draws, got draws={self.draws} with design={self.design}"
            )
        if self.draws > 1000:
            raise ConfigError(f"--perturb: draws: expected at most 1000 draws per start, got {self.draws}")
        if self.seconds is not None:
            _check_range("--perturb: seconds", self.seconds, SECONDS_RANGE)

    def perturbations(self, scene_id: str, start_frame: int) -> list[tuple[Optional[int], StartPerturbation]]:
        """``(draw index or None, perturbation)`` of one start of one scene, in spec order."""
        if self.design == "grid":
            return [(None, StartPerturbation(a, b, c)) for a, b, c in itertools.product(self.lateral, self.heading, self.speed)]
        if self.design == "axes":
            out = [StartPerturbation()]
            out += [StartPerturbation(lateral_m=v) for v in self.lateral if v != 0.0]
            out += [StartPerturbation(heading_deg=v) for v in self.heading if v != 0.0]
            out += [StartPerturbation(speed_scale=v) for v in self.speed if v != 1.0]
            return [(None, p) for p in out]
        rng = np.random.default_rng([int(self.seed) & 0xFFFFFFFF, zlib.crc32(scene_id.encode()), int(start_frame)])
        lo = np.array([min(self.lateral), min(self.heading), min(self.speed)])
        hi = np.array([max(self.lateral), max(self.heading), max(self.speed)])
        draws = np.round(rng.uniform(lo, hi, size=(self.draws, 3)), 2)
        return [(i, StartPerturbation(*map(float, d))) for i, d in enumerate(draws)]

    def starts_for(self, scene: Scene, default_frame: int, offroad_tolerance: float = 0.3) -> tuple[list[RolloutStart], list[str]]:
        """The rollout starts of ``scene`` and a line per start left out: a start time with less
        than :data:`MIN_ROLLOUT_SECONDS` of log after it, or a perturbed start that
        :func:`start_conflict` refuses. ``default_frame``: the start frame without ``starts``
        (the simulator's)."""
        dt = float(scene.dt)
        frames = [default_frame] if self.starts is None else [int(round(t / dt)) for t in self.starts]
        sid = scene.metadata.scene_id
        out, left = [], []
        for f in frames:
            if (scene.num_frames - 1 - f) * dt < MIN_ROLLOUT_SECONDS - 1e-9:
                left.append(
                    f"{sid} from {f * dt:.1f} s: {max(scene.num_frames - 1 - f, 0) * dt:.1f} s of log left, "
                    f"expected >= {MIN_ROLLOUT_SECONDS:g} s"
                )
                continue
            for d, p in self.perturbations(sid, f):
                start = RolloutStart(sid, f, p, round(f * dt, 3), d)
                why = start_conflict(scene, start, offroad_tolerance)
                if why:
                    left.append(f"{start.name}: {why}")
                else:
                    out.append(start)
        return out, left

    @property
    def canonical(self) -> str:
        """The spec as ``--perturb`` items (presets expanded), e.g. ``design=axes lateral=-1,1 ...``."""
        items = [f"design={self.design}"]
        items += [f"{k}={','.join(_fmt(v) for v in getattr(self, k))}" for k in ("lateral", "heading", "speed")]
        if self.design == "draws":
            items += [f"draws={self.draws}", f"seed={self.seed}"]
        if self.starts is not None:
            items.append("start=" + ",".join(_fmt(v) for v in self.starts))
        if self.seconds is not None:
            items.append(f"seconds={_fmt(self.seconds)}")
        return " ".join(items)

    def record(self) -> dict:
        return dict(name=self.name, spec=self.canonical)


# The named benchmark specs (docs/closed_loop.md, "Perturbed starts").
PRESETS = {
    # 7 starts per start time (the log's own, 1 m left / right, 5 degrees left / right, 0.8x / 1.2x
    # speed) at 1, 7 and 13 s, 6 s each: 21 rollouts a 20 s log, windows that do not overlap.
    "standard": PerturbationSpec(
        lateral=(-1.0, 1.0), heading=(-5.0, 5.0), speed=(0.8, 1.2), design="axes", starts=(1.0, 7.0, 13.0), seconds=6.0, name="standard"
    ),
    # Every combination of lateral {-1, 0, 1} m, heading {-5, 0, 5} degrees, speed {0.8, 1, 1.2}x
    # from 1 s, 8 s each: 27 rollouts per log.
    "grid": PerturbationSpec(
        lateral=(-1.0, 0.0, 1.0), heading=(-5.0, 0.0, 5.0), speed=(0.8, 1.0, 1.2), design="grid", starts=(1.0,), seconds=8.0, name="grid"
    ),
}
KEYS = ("lateral", "heading", "speed", "design", "draws", "seed", "start", "seconds")
_UNITS = {"lateral": LATERAL_RANGE, "heading": HEADING_RANGE, "speed": SPEED_RANGE, "start": START_RANGE}


def _number(key: str, text: str, rng: Optional[tuple], integer: bool = False):
    try:
        v = int(text) if integer else float(text)
    except ValueError:
        if rng is None:
            raise ConfigError(f"--perturb: {key}: expected an integer, got {text!r}") from None
        lo, hi, what = rng
        raise ConfigError(f"--perturb: {key}: expected {what} in [{_fmt(lo)}, {_fmt(hi)}], got {text!r}") from None
    if rng is not None:
        _check_range(f"--perturb: {key}", v, rng)
    return v


def parse_perturbation(items: Sequence[str]) -> Optional[PerturbationSpec]:
    """The spec of ``--perturb`` items (each a preset name or ``KEY=V[,V...]``; items may also be
    given space-separated in one string). A preset comes first and later keys replace its values;
    a spec of keys alone starts from the logged start (every axis at zero, ``design=grid``).
    None without items. Errors are one line naming the key."""
    words = [w for item in items for w in str(item).split()]
    if not words:
        return None
    spec, fields = None, {}
    for i, w in enumerate(words):
        key, eq, val = w.partition("=")
        if not eq:
            if w not in PRESETS:
                raise ConfigError(
                    f"--perturb: unknown benchmark spec {w!r}; expected a preset ({', '.join(PRESETS)}) or KEY=VALUES with KEY one of "
                    f"{', '.join(KEYS)}"
                )
            if i:
                raise ConfigError(f"--perturb: preset {w!r}: expected it first, before KEY=VALUES items")
            spec = PRESETS[w]
            continue
        if key not in KEYS:
            raise ConfigError(f"--perturb: unknown key {key!r}; expected one of {', '.join(KEYS)}")
        if key in fields:
            raise ConfigError(f"--perturb: {key}: given twice")
        if key == "design":
            fields[key] = val
        elif key in ("draws", "seed"):
            fields[key] = _number(key, val, None, integer=True)
        elif key == "seconds":
            fields[key] = _number(key, val, SECONDS_RANGE)
        else:
            vals = tuple(_number(key, v, _UNITS[key]) for v in val.split(","))
            fields["starts" if key == "start" else key] = vals
    base = spec or PerturbationSpec()
    if fields and spec is not None:
        fields["name"] = f"{spec.name}+"  # a preset changed by keys is no longer the preset
    if fields.get("design") == "draws" and "draws" not in fields:
        raise ConfigError("--perturb: draws: expected draws=N (N >= 1) with design=draws")
    if "draws" in fields and "design" not in fields:
        fields["design"] = "draws"
    return replace(base, **fields)


__all__ = [
    "StartPerturbation",
    "RolloutStart",
    "PerturbationSpec",
    "PRESETS",
    "KEYS",
    "MIN_ROLLOUT_SECONDS",
    "perturb_start",
    "start_conflict",
    "parse_perturbation",
]
