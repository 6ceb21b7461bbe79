"""Traffic of the procedural world: IDM car following along lane routes, signals, yielding.

Every vehicle (the ego expert is agent 0) drives along a fixed route of lanes at arc position
``s`` with the Intelligent Driver Model. Its speed is also held under a limit profile: the
desired speed capped by ``sqrt(a_lat / kappa)``, planned backwards with the comfortable
deceleration, so vehicles slow down *before* sharp bends. Obstacles are the nearest vehicle
ahead on a shared lane, the stop line of a red signal and the stop point before a crosswalk a
pedestrian is walking on; the IDM interaction term of the most restrictive one applies.
Pedestrians wait at the kerb until no vehicle is about to pass (gap acceptance). All road users
advance together: the time loop is the only Python loop, every step is vectorised over agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import minimum_filter1d, uniform_filter1d

from ...errors import ContractError
from ...scene import AgentClass
from .config import IDMParams, ProceduralConfig
from .network import RoadNetwork


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle to simulate.

    ``s0`` is the arc position (m) along the route of its reference point, which lies
    ``center_offset`` m behind the box centre (0 for traffic; the ego's rear axle is 0.5 m behind
    its footprint centre). A ``desired_speed`` of 0 makes a vehicle that stays stopped.
    ``persistent`` vehicles (the ego) never leave the scene at the end of their route.
    """

    route: tuple[int, ...]
    s0: float
    speed0: float
    desired_speed: float
    length: float
    width: float
    idm: IDMParams = IDMParams()
    spawn_time: float = 0.0
    center_offset: float = 0.0
    persistent: bool = False
    cls: int = AgentClass.VEHICLE  # what the Scene calls it (vehicle or cyclist)


@dataclass(frozen=True)
class SignalPlan:
    """Protected signal phases: arms in ``order`` get green one after another, ``green`` s each,
    followed by ``all_red`` s of clearance; the first phase starts at ``start`` s."""

    order: tuple[int, ...]
    start: float
    green: float
    all_red: float

    def green_arms(self, times: np.ndarray, num_arms: int) -> np.ndarray:
        """``[T, num_arms]`` bool: which arms have green at each of ``times`` ``[T]`` (s)."""
        slot = self.green + self.all_red
        phase = (np.asarray(times, dtype=np.float64) - self.start) % (slot * len(self.order))
        idx = np.minimum((phase // slot).astype(np.int64), len(self.order) - 1)
        arm = np.asarray(self.order)[idx]
        return (np.arange(num_arms)[None, :] == arm[:, None]) & (phase - idx * slot < self.green)[:, None]


@dataclass(frozen=True)
class Pedestrians:
    """Pedestrian tracks: xy [P, T, 2] (m), yaw [P], velocity [P, T, 2] (m/s), valid [P, T]."""

    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray

    @staticmethod
    def empty(num_frames: int) -> "Pedestrians":
        return Pedestrians(np.zeros((0, num_frames, 2)), np.zeros(0), np.zeros((0, num_frames, 2)), np.zeros((0, num_frames), bool))


@dataclass(frozen=True)
class PedestrianPlan:
    """Pedestrians who cross on crosswalks, ``P`` of them.

    Each arrives at the kerb at ``appear`` [P] s, standing at ``start`` [P, 2] (m) and facing
    along ``walk`` [P, 2] (unit); it waits there until no vehicle is about to pass the crosswalk
    ``crosswalk`` [P] (index), then walks ``length`` [P] m at ``speed`` [P] m/s and is gone.
    One who appeared before the first frame is already walking (or has left).
    """

    crosswalk: np.ndarray
    start: np.ndarray
    walk: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    appear: np.ndarray

    def __len__(self) -> int:
        return len(self.speed)


@dataclass(frozen=True)
class Tracks:
    """Simulated road users, ``A`` vehicles over ``T`` frames, and the pedestrians.

    s, speed [A, T] arc position (m) and speed (m/s); active [A, T] bool;
    xy [A, T, 2] reference points (m; the box centre lies ``center_offset`` ahead), yaw [A, T]
    heading (rad); gap [A, T] bumper gap to the vehicle ahead (m, inf where none).
    """

    s: np.ndarray
    speed: np.ndarray
    active: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    gap: np.ndarray
    peds: Pedestrians


class _Routes:
    """Routes resampled at exactly ``ds`` metres and packed into padded ``[A, N]`` tables."""

    def __init__(self, net: RoadNetwork, specs: list[VehicleSpec], ds: float):
        self.ds = ds
        a = len(specs)
        per = []
        r = max(len(sp.route) for sp in specs)
        self.lane_start = np.full((a, r + 1), np.inf)  # arc position where each route lane starts
        self.lane_ids = np.zeros((a, r), dtype=np.int64)
        self.lane_offset = np.full((a, len(net.lanes)), np.nan)  # [i, lane]: its start along i's route
        predecessors: dict[int, list[int]] = {}
        for lane, nxt in net.successors.items():
            for n in nxt:
                predecessors.setdefault(n, []).append(lane)
        for i, spec in enumerate(specs):
            if not spec.route or not all(0 <= lid < len(net.lanes) for lid in spec.route):
                raise ContractError(f"VehicleSpec.route: expected lane ids 0..{len(net.lanes) - 1}, got {spec.route} (vehicle {i})")
            pts = [net.lanes[spec.route[0]].points]
            for lid in spec.route[1:]:
                pts.append(net.lanes[lid].points[1:])  # consecutive lanes share their junction point
            pts = np.concatenate(pts)
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            n = int(cum[-1] // ds) + 1
            s = np.arange(n) * ds
            per.append(np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1))
            start = 0.0
            for k, lid in enumerate(spec.route):
                self.lane_start[i, k] = start
                self.lane_ids[i, k] = lid
                self.lane_offset[i, lid] = start
                start += net.lanes[lid].length
            self.lane_ids[i, len(spec.route) :] = spec.route[-1]
            for k, lid in enumerate(spec.route):
                for sib in net.siblings.get(lid, []):
                    if np.isnan(self.lane_offset[i, sib]):
                        self.lane_offset[i, sib] = self.lane_start[i, k]
                # lanes merging into this one: a vehicle on them is placed by its distance to the
                # merge point (zipper order), so two vehicles never reach the merge together
                for pred in predecessors.get(lid, []):
                    if k > 0 and pred != spec.route[k - 1] and np.isnan(self.lane_offset[i, pred]):
                        self.lane_offset[i, pred] = self.lane_start[i, k] - net.lanes[pred].length
        self.num_points = np.array([len(p) for p in per])
        self.length = (self.num_points - 1) * ds
        nmax = int(self.num_points.max())
        self.xy = np.stack([np.concatenate([p, np.repeat(p[-1:], nmax - len(p), 0)]) for p in per])  # [A, N, 2]
        d = np.gradient(self.xy, axis=1)
        self.yaw = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=1)
        kappa = np.abs(np.gradient(self.yaw, ds, axis=1))
        # padding repeats the last point: zero tangent there, so reuse the last real heading
        valid = np.arange(nmax)[None, :] < self.num_points[:, None] - 1
        last_yaw = np.take_along_axis(self.yaw, (self.num_points - 2)[:, None].clip(0), axis=1)
        self.yaw = np.where(valid, self.yaw, last_yaw)
        self.kappa = np.where(valid, kappa, 0.0)

    def index(self, s: np.ndarray):
        """Segment index ``[...]`` and fraction for arc positions ``s`` ``[A, ...]``."""
        f = np.clip(s / self.ds, 0.0, (self.num_points - 1).reshape((-1,) + (1,) * (s.ndim - 1)))
        i = np.minimum(np.floor(f).astype(np.int64), self.xy.shape[1] - 2)
        return i, f - i

    def lookup(self, s: np.ndarray):
        """Positions ``[A, T, 2]`` and headings ``[A, T]`` at arc positions ``s`` ``[A, T]``."""
        i, w = self.index(s)
        p0 = np.take_along_axis(self.xy, i[..., None], axis=1)
        p1 = np.take_along_axis(self.xy, i[..., None] + 1, axis=1)
        y0 = np.take_along_axis(self.yaw, i, axis=1)
        y1 = np.take_along_axis(self.yaw, i + 1, axis=1)
        return p0 + w[..., None] * (p1 - p0), y0 + w * (y1 - y0)


def _speed_limits(routes: _Routes, specs: list[VehicleSpec], smooth: float) -> np.ndarray:
    """``[A, N]`` speed limit along each route: desired speed, curvature limit, planned braking."""
    a_lat = np.array([sp.idm.lateral_accel for sp in specs])[:, None]
    b = np.array([sp.idm.comfort_decel for sp in specs])[:, None]
    v_des = np.array([sp.desired_speed for sp in specs])[:, None]
    vlim = np.minimum(v_des, np.sqrt(a_lat / np.maximum(routes.kappa, 1e-6)))
    s = np.arange(vlim.shape[1])[None, :] * routes.ds
    # v(s)^2 <= min_{s' >= s} vlim(s')^2 + 2 b (s' - s): a reverse running minimum
    reach = np.minimum.accumulate((vlim**2 + 2 * b * s)[:, ::-1], axis=1)[:, ::-1] - 2 * b * s
    profile = np.sqrt(np.maximum(reach, 0.0))
    # Round the corners of the profile so braking and the bend ramp in instead of stepping (jerk):
    # a sliding minimum then a sliding mean of the same window never exceeds the limit.
    w = max(int(round(smooth / routes.ds)), 1)
    return uniform_filter1d(minimum_filter1d(profile, w, axis=1, mode="nearest"), w, axis=1, mode="nearest")


def _crosswalk_crossings(net: RoadNetwork, routes: _Routes, stop_margin: float):
    """Where each route meets each crosswalk: the arc position ``stop_margin`` m before it enters
    and the one where it leaves ``[A, C]`` (NaN: never), and the centre of the crossed stretch
    ``[A, C, 2]`` (m)."""
    a, c = len(routes.length), len(net.crosswalks)
    s_stop = np.full((a, c), np.nan)
    s_exit = np.full((a, c), np.nan)
    centre = np.zeros((a, c, 2))
    inside_len = np.arange(routes.xy.shape[1])[None, :] < routes.num_points[:, None]
    for k, cw in enumerate(net.crosswalks):
        rel = routes.xy - cw.center
        along = rel @ cw.walk_dir
        across = rel @ np.array([-cw.walk_dir[1], cw.walk_dir[0]])
        inside = (np.abs(along) <= cw.half_length) & (np.abs(across) <= cw.half_depth) & inside_len
        hit = inside.any(axis=1)
        first = inside.argmax(axis=1)
        s_stop[hit, k] = first[hit] * routes.ds - stop_margin
        last = inside.shape[1] - 1 - inside[:, ::-1].argmax(axis=1)
        s_exit[hit, k] = last[hit] * routes.ds
        w = inside / np.maximum(inside.sum(axis=1, keepdims=True), 1)
        centre[:, k] = np.einsum("an,anx->ax", w, routes.xy)
        centre[~hit, k] = np.nan  # never crossed: no pedestrian can be near it
    return s_stop, s_exit, centre


# long: one frame loop (leaders, stop lines, pedestrians, IDM) over state every part reads and writes; split, each would take a dozen arrays
def simulate(
    net: RoadNetwork,
    specs: list[VehicleSpec],
    times: np.ndarray,
    cfg: ProceduralConfig,
    peds: PedestrianPlan | None = None,
    signals: SignalPlan | None = None,
) -> Tracks:
    """Simulate ``specs`` and ``peds`` on ``net`` over ``times`` ``[T]`` (s, uniform step).

    See the module doc for the vehicles. A waiting pedestrian starts across when no vehicle is
    on its crosswalk or moving towards it within ``ped_accept_time`` s plus
    ``ped_accept_distance`` m; vehicles yield to walking pedestrians.
    """
    t_n = len(times)
    dt = float(times[1] - times[0]) if t_n > 1 else cfg.dt
    routes = _Routes(net, specs, cfg.point_spacing)
    vlim_table = _speed_limits(routes, specs, cfg.speed_smoothing)
    a_n = len(specs)
    ar = np.arange(a_n)

    def col(name):
        return np.array([getattr(sp.idm, name) for sp in specs])

    a_max, b_comf, b_max = col("max_accel"), col("comfort_decel"), col("max_decel")
    headway, s_min, delta = col("time_headway"), col("min_gap"), col("delta")
    v_des = np.array([sp.desired_speed for sp in specs])
    centre_off = np.array([sp.center_offset for sp in specs])
    half_len = np.array([sp.length / 2 for sp in specs])
    front = centre_off + half_len
    spawn = np.array([sp.spawn_time for sp in specs])
    persistent = np.array([sp.persistent for sp in specs])
    sig_arm = np.full(a_n, -1)
    s_stopline = np.full(a_n, np.nan)
    for i, sp in enumerate(specs):
        lane = net.lanes[sp.route[0]]
        if lane.arm >= 0:
            sig_arm[i], s_stopline[i] = lane.arm, lane.stop_s
    cw_stop, cw_exit, cw_centre = _crosswalk_crossings(net, routes, cfg.yield_stop_margin)
    cw_entry = cw_stop + cfg.yield_stop_margin

    # Obstacles that do not depend on the vehicles, for every frame at once.
    has_signal = sig_arm >= 0
    if signals is not None:
        green = signals.green_arms(times, max(net.num_arms, 1))  # [T, arms]
        green_at = has_signal[None, :] & green[:, sig_arm.clip(0)]  # [T, A]
    p_n = len(peds) if peds is not None and len(net.crosswalks) else 0
    ped_xy, ped_vel = np.zeros((p_n, t_n, 2)), np.zeros((p_n, t_n, 2))
    ped_valid = np.zeros((p_n, t_n), dtype=bool)
    if p_n:
        walking = peds.appear < times[0]  # appeared earlier: already on its way
        progress = np.where(walking, (times[0] - peds.appear) * peds.speed, 0.0)
        walk_vel = peds.walk * peds.speed[:, None]
        # Pedestrians walk straight, so relative to each vehicle path's crossing point (on their
        # own crosswalk) the distance still to walk is `to_path - progress` and the sideways
        # offset is fixed: [A, P] tables.
        rel = cw_centre[:, peds.crosswalk] - peds.start[None]  # [A, P, 2]
        to_path = (rel * peds.walk[None]).sum(-1)
        beside = np.abs(rel[..., 0] * peds.walk[None, :, 1] - rel[..., 1] * peds.walk[None, :, 0]) < cfg.ped_yield_radius
        ped_on_cw = np.eye(len(net.crosswalks))[peds.crosswalk]  # [P, C] one-hot

    s = np.array([sp.s0 for sp in specs], dtype=np.float64)
    v = np.array([sp.speed0 for sp in specs], dtype=np.float64)
    active = spawn <= times[0]
    done = np.zeros(a_n, dtype=bool)
    committed = np.zeros(a_n, dtype=bool)
    out_s, out_v, out_gap = (np.zeros((a_n, t_n)) for _ in range(3))
    out_a = np.zeros((a_n, t_n), dtype=bool)
    not_self = ~np.eye(a_n, dtype=bool)
    sqrt_ab = 2.0 * np.sqrt(a_max * b_comf)
    stops = v_des <= 0
    last_idx = routes.num_points - 1
    inf = np.full(a_n, np.inf)
    yielding = np.zeros((a_n, len(net.crosswalks)), dtype=bool)  # [A, C] stopping for a pedestrian there

    for t in range(t_n):
        # --- leader on a shared lane: j's position expressed along i's route
        k = (s[:, None] >= routes.lane_start[:, 1:]).sum(axis=1)
        lane_j = routes.lane_ids[ar, k]
        sigma_j = s - routes.lane_start[ar, k]
        pos = routes.lane_offset[:, lane_j] + (sigma_j + centre_off)[None, :]  # [i, j] j's box centre
        ahead = active[None, :] & not_self & (pos > (s + centre_off)[:, None])
        # bumper gap: j's rear (centre - half length) minus i's front
        gaps = np.where(ahead, pos - half_len[None, :] - (s + front)[:, None], np.inf)
        lead = gaps.argmin(axis=1)
        gap = gaps[ar, lead]
        pending = ~active & ~done & (spawn <= times[t])
        if pending.any():  # spawns wait until their entry is clear, ahead and alongside
            overlap = np.abs(pos - (s + centre_off)[:, None]) < half_len[:, None] + half_len[None, :] + s_min[:, None]
            crowded = (active[None, :] & not_self & overlap).any(axis=1)
            enter = pending & ~crowded & (gap > s_min + v * headway + 5.0)
            if enter.sum() > 1:  # pending vehicles do not see each other: one entry per lane and step
                cand = np.flatnonzero(enter)
                _, first = np.unique(routes.lane_ids[cand, 0], return_index=True)
                enter[:] = False
                enter[cand[first]] = True
            active |= enter

        # --- stationary obstacles: red stop lines and crosswalks in use
        gap_stop = inf
        if signals is not None:
            g_line = s_stopline - (s + front)
            is_green = green_at[t]
            committed |= has_signal & ((g_line < 0) | (is_green & (g_line < np.maximum(v * v / (2 * b_comf), v))))
            gap_stop = np.where(has_signal & ~is_green & ~committed, np.maximum(g_line, 0.1), inf)
        if p_n:
            present = (peds.appear <= times[t]) & (progress < peds.length)
            rear = s + centre_off - half_len
            reach = np.where(v > 0.5, v * cfg.ped_accept_time + cfg.ped_accept_distance, 0.0)
            threat = active[:, None] & (cw_entry - (s + front)[:, None] < reach[:, None]) & (rear[:, None] < cw_exit)
            walking |= present & ~threat.any(axis=0)[peds.crosswalk]
            moving_ped = walking & present
            pos = peds.start + peds.walk * progress[:, None]
            ped_xy[:, t], ped_valid[:, t] = pos, present
            ped_vel[:, t] = np.where(moving_ped[:, None], walk_vel, 0.0)
            # [A, C]: a walking pedestrian on the crossing that has not yet cleared this path
            blocks = moving_ped[None, :] & beside & (to_path - progress[None, :] > -cfg.ped_clear_distance)
            busy = (blocks.astype(np.float64) @ ped_on_cw) > 0
            progress = np.where(moving_ped, progress + peds.speed * dt, progress)
            g_cw = cw_stop - (s + front)[:, None]
            # yield when it can still stop gently (IDM brakes gently from its desired gap
            # s0 + vT onwards), and keep yielding until the crossing is free
            can_stop = g_cw >= (s_min + v * headway + v * v / (2.0 * cfg.yield_decel))[:, None]
            yielding = busy & (g_cw > -cfg.yield_stop_margin) & (yielding | can_stop)
            gap_stop = np.minimum(gap_stop, np.where(yielding, np.maximum(g_cw, 0.1), np.inf).min(axis=1))
        if t == 0:
            # Start on the planned profile and at a speed IDM is content with for the obstacles
            # ahead, so a scene does not open with an emergency brake.
            v_plan = vlim_table[ar, np.minimum((s / routes.ds).astype(np.int64), last_idx)]
            room = np.maximum(np.minimum(gap, gap_stop) - s_min, 0.0)
            v = np.minimum(v, np.minimum(v_plan, np.minimum(np.sqrt(2.0 * b_comf * room), room / headway)))
        dv = v - v[lead]
        out_s[:, t], out_v[:, t], out_a[:, t], out_gap[:, t] = s, v, active, np.where(active, gap, np.inf)

        # --- IDM (x / inf = 0 drops absent obstacles)
        v0 = np.maximum(vlim_table[ar, np.minimum((s / routes.ds).astype(np.int64), last_idx)], 1e-3)
        free = 1.0 - (v / v0) ** delta
        # IDM's free-road term only nudges a vehicle that is above its limit; to hold the planned
        # profile (and so the lateral-acceleration bound) brake to meet the limit a short
        # `preview` ahead (about one step: the profile already contains the braking envelope).
        preview = np.maximum(v * cfg.speed_preview, routes.ds)
        v_ahead = vlim_table[ar, np.minimum(((s + preview) / routes.ds).astype(np.int64), last_idx)]
        acc_limit = (v_ahead * v_ahead - v * v) / (2.0 * preview)
        s_star_lead = s_min + np.maximum(0.0, v * headway + v * dv / sqrt_ab)
        s_star_stop = s_min + v * headway + v * v / sqrt_ab
        inter = np.maximum((s_star_lead / np.maximum(gap, 0.1)) ** 2, (s_star_stop / gap_stop) ** 2)
        acc = np.minimum(a_max * (free - inter), np.where(v > v_ahead, acc_limit, np.inf))
        acc = np.where(stops, np.minimum(acc, -v / dt), acc)  # a vehicle that wants to stand still
        acc = np.minimum(np.maximum(acc, -b_max), a_max)
        v_new = np.maximum(v + acc * dt, 0.0)
        s = np.where(active, s + 0.5 * (v + v_new) * dt, s)
        v = np.where(active, v_new, v)
        s = np.where(persistent, np.minimum(s, routes.length), s)
        finished = ~persistent & active & (s >= routes.length)
        done |= finished
        active &= ~finished

    xy, yaw = routes.lookup(np.minimum(out_s, routes.length[:, None]))
    yaw_p = np.arctan2(peds.walk[:, 1], peds.walk[:, 0]) if p_n else np.zeros(0)
    return Tracks(out_s, out_v, out_a, xy, yaw, out_gap, Pedestrians(ped_xy, yaw_p, ped_vel, ped_valid))
