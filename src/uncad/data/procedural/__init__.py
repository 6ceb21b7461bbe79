"""The procedural world: random road layouts with traffic, pedestrians and an expert ego.

``generate_scene(seed, config)`` builds one :class:`uncad.scene.Scene` (world frame, 10 Hz,
``metadata.source == "procedural"``), deterministic per seed: all randomness comes from one
``numpy.random.default_rng(seed)``. A scene is one of four layouts (straight road, a curve with
radius 8–200 m, a 4-way or a T intersection with signals and turn connectors); see
``docs/data.md`` ("Procedural world") for what each contains and the command histogram.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from ...geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, rotation, wrap_angle
from ...scene import AgentClass, Command, Scene, SceneMetadata, command_from_future
from .config import LAYOUTS, TURNS, IDMParams, ProceduralConfig
from .network import RoadNetwork, curve_network, intersection_network, straight_network
from .traffic import PedestrianPlan, Pedestrians, SignalPlan, Tracks, VehicleSpec, simulate

__all__ = [
    "IDMParams",
    "PedestrianPlan",
    "ProceduralConfig",
    "RoadNetwork",
    "SignalPlan",
    "Tracks",
    "VehicleSpec",
    "command_histogram",
    "generate_scene",
    "generate_scenes",
    "simulate",
]

LICENCE = "generated (Apache-2.0)"


def _p(weights: Sequence[float]) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    return w / w.sum()


def _routes_from(net: RoadNetwork, root: int, rng: np.random.Generator) -> tuple[int, ...]:
    route = [root]
    while net.successors.get(route[-1]):
        nxt = net.successors[route[-1]]
        route.append(nxt[int(rng.integers(len(nxt)))])
    return tuple(route)


def _front_limit(lane) -> float:
    """How far along ``lane`` a placed vehicle's front may reach: behind its stop line (a car
    already over the line at red would count as committed and cross into the other phase)."""
    return lane.stop_s - 0.5 if np.isfinite(lane.stop_s) else lane.length - 10.0


def _road_user(rng: np.random.Generator, cfg: ProceduralConfig, car_length: float) -> tuple[int, float, float, float]:
    """(class, length, width, desired speed) of one lane-following road user: a car, or with
    ``cyclist_prob`` a cyclist riding in the lane (slower, so traffic queues behind it)."""
    if rng.random() < cfg.cyclist_prob:
        return (
            AgentClass.CYCLIST,
            float(rng.uniform(*cfg.cyclist_length)),
            float(rng.uniform(*cfg.cyclist_width)),
            float(rng.uniform(*cfg.cyclist_speed)),
        )
    return AgentClass.VEHICLE, car_length, float(rng.uniform(*cfg.vehicle_width)), float(rng.uniform(*cfg.vehicle_speed))


def _place_traffic(
    rng: np.random.Generator, net: RoadNetwork, cfg: ProceduralConfig, ego: VehicleSpec, duration: float
) -> list[VehicleSpec]:
    """Vehicles spread along every entry lane at t = 0 plus later arrivals at the lanes' far ends.

    Initial speeds let each vehicle stop comfortably before its stop line; nothing is placed
    within a safe distance of the ego.
    """
    specs: list[VehicleSpec] = []
    ego_centre = ego.s0 + ego.center_offset
    idm = cfg.vehicle_idm
    for root in net.roots:
        lane = net.lanes[root]
        limit = _front_limit(lane)
        s = float(rng.uniform(0.0, cfg.vehicle_gap[1]))
        while True:
            length = float(rng.uniform(*cfg.vehicle_length))
            s += length / 2
            if s + length / 2 > limit:
                break
            near_ego = root == ego.route[0] and abs(s - ego_centre) < length / 2 + EGO_LENGTH / 2 + 8.0
            if not near_ego:
                cls, length, width, v_des = _road_user(rng, cfg, length)
                v0 = v_des * float(rng.uniform(0.5, 1.0))
                if np.isfinite(lane.stop_s):
                    v0 = min(v0, float(np.sqrt(2 * idm.comfort_decel * max(lane.stop_s - s - length / 2 - 0.5, 0.0))))
                specs.append(VehicleSpec(_routes_from(net, root, rng), s, v0, v_des, length, width, idm, cls=cls))
            s += length / 2 + float(rng.uniform(*cfg.vehicle_gap))
        if root not in net.entries:
            continue
        for t_spawn in np.sort(rng.uniform(0.0, duration, rng.poisson(cfg.spawn_rate * duration))):
            cls, length, width, v_des = _road_user(rng, cfg, float(rng.uniform(*cfg.vehicle_length)))
            specs.append(
                VehicleSpec(
                    _routes_from(net, root, rng), length / 2, 0.8 * v_des, v_des, length, width, idm, spawn_time=float(t_spawn), cls=cls
                )
            )
    if len(specs) > cfg.max_vehicles:
        keep = np.sort(rng.choice(len(specs), cfg.max_vehicles, replace=False))
        specs = [specs[i] for i in keep]
    # A lead vehicle the expert has to follow (and often stop behind at a signal), on its route.
    lane = net.lanes[ego.route[0]]
    s_lead = ego_centre + EGO_LENGTH / 2 + float(rng.uniform(10.0, 35.0))  # its rear bumper
    clear = not any(sp.route[0] == ego.route[0] and sp.spawn_time == 0 and ego_centre < sp.s0 < s_lead + 15.0 for sp in specs)
    length, width = float(rng.uniform(*cfg.vehicle_length)), float(rng.uniform(*cfg.vehicle_width))
    if rng.random() < cfg.ego_lead_prob and clear and s_lead + length < _front_limit(lane):
        v_des = float(rng.uniform(*cfg.vehicle_speed))
        v0 = min(ego.speed0, v_des)
        if np.isfinite(lane.stop_s):
            v0 = min(v0, float(np.sqrt(2 * idm.comfort_decel * max(lane.stop_s - s_lead - length - 1.0, 0.0))))
        specs.append(VehicleSpec(ego.route, s_lead + length / 2, v0, v_des, length, width, idm))
    return specs


def _pedestrians(rng: np.random.Generator, net: RoadNetwork, cfg: ProceduralConfig, times: np.ndarray) -> PedestrianPlan | None:
    """Pedestrians who cross a crosswalk (either way) from 1 m off one kerb to 1 m off the other,
    arriving at the kerb during the scene."""
    n = int(rng.integers(cfg.pedestrians[0], cfg.pedestrians[1] + 1)) if net.crosswalks else 0
    if n == 0:
        return None
    cw_idx = rng.integers(len(net.crosswalks), size=n)
    direction = rng.choice([-1.0, 1.0], size=n)
    speed = rng.uniform(*cfg.ped_speed, size=n)
    lateral = rng.uniform(-0.7, 0.7, size=n)
    half_len = np.array([net.crosswalks[i].half_length for i in cw_idx]) + 1.0
    length = 2 * half_len
    # everyone starts at the kerb, so gap acceptance decides every crossing (one already on the
    # road at the first frame could be in front of a car that can no longer stop gently)
    appear = rng.uniform(times[0], times[-1])
    centre = np.stack([net.crosswalks[i].center for i in cw_idx])
    walk = np.stack([net.crosswalks[i].walk_dir for i in cw_idx]) * direction[:, None]
    normal = np.stack([-walk[:, 1], walk[:, 0]], -1)
    depth = np.array([net.crosswalks[i].half_depth for i in cw_idx])
    start = centre - walk * half_len[:, None] + normal * (lateral * depth)[:, None]
    return PedestrianPlan(cw_idx, start, walk, speed, length, appear)


def _parked(rng: np.random.Generator, net: RoadNetwork, cfg: ProceduralConfig):
    """Parked cars along the shoulders, kept clear of crosswalks: (xy [K, 2], yaw [K], size [K, 2])."""
    xy, yaw, size = [], [], []
    for strip in net.parking:
        step = np.linalg.norm(strip.points[1] - strip.points[0])
        cum = np.arange(len(strip.points)) * step
        s = float(rng.uniform(0.0, cfg.parked_spacing[1]))
        while len(xy) < cfg.max_parked:
            length = float(rng.uniform(*cfg.vehicle_length))
            s += length / 2
            if s > cum[-1] - length / 2:
                break
            p = np.array([np.interp(s, cum, strip.points[:, 0]), np.interp(s, cum, strip.points[:, 1])])
            clear = all(
                abs((p - cw.center) @ np.array([-cw.walk_dir[1], cw.walk_dir[0]])) > cw.half_depth + length / 2 + 1.0
                or abs((p - cw.center) @ cw.walk_dir) > cw.half_length + 3.0
                for cw in net.crosswalks
            )
            if clear:
                xy.append(p)
                yaw.append(float(np.interp(s, cum, strip.heading)))
                size.append((length, float(rng.uniform(*cfg.vehicle_width))))
            s += length / 2 + float(rng.uniform(*cfg.parked_spacing))
    return np.array(xy).reshape(-1, 2), np.array(yaw), np.array(size).reshape(-1, 2)


def build_layout(rng: np.random.Generator, cfg: ProceduralConfig, layout: str, ego_reach: float) -> RoadNetwork:
    """One road network of ``layout`` (one of ``LAYOUTS``) reaching ``ego_reach`` m past the ego."""
    width = float(rng.uniform(*cfg.lane_width))
    if layout == "straight":
        return straight_network(rng, cfg, ego_reach, width)
    if layout == "curve":
        return curve_network(rng, cfg, ego_reach, width)
    t_junction = layout == "t_junction"
    turn_p = np.asarray(cfg.ego_turn_probs, dtype=np.float64)
    turn = TURNS[int(rng.choice(3, p=_p(turn_p)))]
    return intersection_network(rng, cfg, ego_reach, width, t_junction, turn)


def generate_scene(seed: int, config: ProceduralConfig = ProceduralConfig()) -> Scene:
    """One procedural scene, deterministic per ``seed``.

    World frame, ``config.dt`` steps (10 Hz), ``config.duration`` seconds. Agents: vehicles
    following lanes (IDM, signals, yielding), pedestrians on crosswalks, parked cars on shoulders.
    ``metadata.extra`` records the layout and its parameters (``layout``, ``lanes``,
    ``lane_width``, curve radii, ``ego_turn``, ...) in the local layout frame together with the
    world placement (``world_yaw``, ``world_offset``).
    """
    cfg = config
    rng = np.random.default_rng(seed)
    layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=_p(cfg.layout_probs)))]
    duration = float(rng.uniform(*cfg.duration))
    t_n = int(round(duration / cfg.dt)) + 1
    times = np.arange(t_n) * cfg.dt
    ego_speed = float(rng.uniform(*cfg.ego_speed))
    net = build_layout(rng, cfg, layout, ego_speed * times[-1])

    ego = VehicleSpec(
        net.ego_route,
        net.ego_s0,
        ego_speed * float(rng.uniform(*cfg.ego_initial_speed_frac)),
        ego_speed,
        EGO_LENGTH,
        EGO_WIDTH,
        cfg.ego_idm,
        center_offset=EGO_CENTER_OFFSET,
        persistent=True,
    )
    vehicles = _place_traffic(rng, net, cfg, ego, times[-1])
    peds = _pedestrians(rng, net, cfg, times)
    signals = None
    if net.num_arms:
        arms = net.info["arms"]
        first = int(rng.integers(len(arms)))
        order = tuple(arms[first:] + arms[:first])
        green = float(rng.uniform(*cfg.green_time))
        slot = green + cfg.all_red_time
        ego_start = float(rng.uniform(*cfg.ego_green_start))
        signals = SignalPlan(order, ego_start - order.index(0) * slot, green, cfg.all_red_time)
    tracks = simulate(net, [ego, *vehicles], times, cfg, peds, signals)
    parked_xy, parked_yaw, parked_size = _parked(rng, net, cfg)
    drivable = net.drivable(cfg.simplify_tolerance)
    elements = net.map_elements(drivable, cfg.simplify_tolerance)
    return _assemble(seed, cfg, rng, net, times, tracks, vehicles, tracks.peds, (parked_xy, parked_yaw, parked_size), drivable, elements)


def _assemble(seed, cfg, rng, net, times, tracks: Tracks, vehicles, peds: Pedestrians, parked, drivable, elements) -> Scene:
    """Stack ego, traffic, pedestrians and parked cars into Scene arrays and place them in the world."""
    t_n = len(times)
    parked_xy, parked_yaw, parked_size = parked
    veh_valid = tracks.active[1:]
    keep = veh_valid.any(axis=1)
    v_xy, v_yaw, v_speed, veh_valid = tracks.xy[1:][keep], tracks.yaw[1:][keep], tracks.speed[1:][keep], veh_valid[keep]
    v_size = np.array([(sp.length, sp.width) for sp in vehicles]).reshape(-1, 2)[keep]
    v_cls = np.array([sp.cls for sp in vehicles], dtype=np.int64)[keep]
    v_vel = v_speed[..., None] * np.stack([np.cos(v_yaw), np.sin(v_yaw)], -1)
    n_p, n_k = len(peds.xy), len(parked_xy)

    agent_xy = np.concatenate([v_xy, peds.xy, np.repeat(parked_xy[:, None], t_n, 1)])
    agent_yaw = np.concatenate([v_yaw, np.repeat(peds.yaw[:, None], t_n, 1), np.repeat(parked_yaw[:, None], t_n, 1)])
    agent_vel = np.concatenate([v_vel, peds.velocity, np.zeros((n_k, t_n, 2))])
    agent_valid = np.concatenate([veh_valid, peds.valid, np.ones((n_k, t_n), bool)])
    agent_size = np.concatenate([v_size, np.tile(np.asarray(cfg.ped_size, np.float64), (n_p, 1)), parked_size]).reshape(-1, 2)
    agent_cls = np.concatenate([v_cls, np.full(n_p, AgentClass.PEDESTRIAN), np.full(n_k, AgentClass.VEHICLE)]).astype(np.int64)
    kind = {AgentClass.VEHICLE: "vehicle", AgentClass.CYCLIST: "cyclist"}
    ids = [f"{kind[c]}:{i}" for i, c in enumerate(v_cls)] + [f"pedestrian:{i}" for i in range(n_p)] + [f"parked:{i}" for i in range(n_k)]

    # World placement: a random rigid transform so no heading or position is special.
    yaw0 = float(rng.uniform(-np.pi, np.pi))
    off = rng.uniform(-cfg.world_offset, cfg.world_offset, size=2)
    rot = rotation(yaw0)

    def place(p: np.ndarray) -> np.ndarray:
        return p @ rot.T + off

    inv = ~agent_valid[..., None]
    agent_xy = np.where(inv, 0.0, place(agent_xy))
    agent_vel = np.where(inv, 0.0, agent_vel @ rot.T)
    agent_yaw = np.where(agent_valid, wrap_angle(agent_yaw + yaw0), 0.0)
    elements = [type(e)(e.cls, place(e.points), e.closed, e.element_id) for e in elements]
    drivable = shapely.transform(drivable, place)
    info = {**net.info, "seed": int(seed), "world_yaw": yaw0, "world_offset": off.tolist(), "ego_route": list(net.ego_route)}
    return Scene(
        timestamps=times.astype(np.float64),
        ego_xy=place(tracks.xy[0]),
        ego_yaw=wrap_angle(tracks.yaw[0] + yaw0),
        agent_ids=ids,
        agent_cls=agent_cls,
        agent_xy=agent_xy,
        agent_yaw=agent_yaw,
        agent_size=agent_size,
        agent_vel=agent_vel,
        agent_valid=agent_valid,
        map_elements=elements,
        drivable=drivable,
        metadata=SceneMetadata("procedural", f"procedural-{seed}", LICENCE, city="procedural", extra=info),
        dt=cfg.dt,
    )


def generate_scenes(n: int, seed: int, config: ProceduralConfig = ProceduralConfig()) -> list[Scene]:
    """``n`` scenes; scene ``i`` is ``generate_scene(s_i)`` with ``s_i`` drawn from ``default_rng(seed)``
    (recorded in ``metadata.extra["seed"]``), so batches with different seeds do not overlap."""
    seeds = np.random.default_rng(seed).integers(0, 2**62, size=n)
    return [generate_scene(int(s), config) for s in seeds]


def command_histogram(scenes: Sequence[Scene], step: int = 5, horizon: int = 30) -> dict[Command, int]:
    """Count driving commands at sample frames ``0, step, 2*step, ...`` of each scene.

    The command follows :func:`uncad.scene.command_from_future` on the ego's future at
    ``step, 2*step, ..., horizon`` frames ahead (0.5 … 3.0 s at 10 Hz) in the ego frame of the
    sample frame. Only sample frames with the complete future are counted.
    """
    counts = {c: 0 for c in Command}
    offsets = np.arange(step, horizon + 1, step)
    for sc in scenes:
        frames = np.arange(0, sc.num_frames - horizon, step)
        if not len(frames):
            continue
        fut = sc.ego_xy[frames[:, None] + offsets[None, :]]  # [S, T_f, 2]
        d = fut - sc.ego_xy[frames][:, None, :]
        c, s_ = np.cos(sc.ego_yaw[frames])[:, None], np.sin(sc.ego_yaw[frames])[:, None]
        local = np.stack([c * d[..., 0] + s_ * d[..., 1], -s_ * d[..., 0] + c * d[..., 1]], -1)
        mask = np.ones(len(offsets), dtype=bool)
        for row in local:
            counts[command_from_future(row, mask)] += 1
    return counts
