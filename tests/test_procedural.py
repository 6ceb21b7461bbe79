"""The procedural world: determinism, validity, layouts, car following and the ego expert."""

from dataclasses import replace

import numpy as np
import pytest
import shapely

from uncad.data.procedural import (
    IDMParams,
    ProceduralConfig,
    SignalPlan,
    VehicleSpec,
    command_histogram,
    generate_scene,
    generate_scenes,
    simulate,
)
from uncad.data.procedural.network import Crosswalk, Lane, RoadNetwork, densify
from uncad.data.procedural.traffic import PedestrianPlan
from uncad.errors import ConfigError, ContractError
from uncad.geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners
from uncad.scene import AgentClass, Command, MapClass, Scene, SceneMetadata

CFG = ProceduralConfig()


@pytest.fixture(scope="module")
def batch():
    return generate_scenes(40, seed=2024)


def _footprint_centres(sc: Scene) -> np.ndarray:
    return sc.ego_xy + EGO_CENTER_OFFSET * np.stack([np.cos(sc.ego_yaw), np.sin(sc.ego_yaw)], -1)


def _arrays(sc: Scene):
    return [sc.timestamps, sc.ego_xy, sc.ego_yaw, sc.agent_cls, sc.agent_xy, sc.agent_yaw, sc.agent_size, sc.agent_vel, sc.agent_valid]


# ----------------------------------------------------------------------------------------------
# Determinism and the Scene contract
# ----------------------------------------------------------------------------------------------


def test_same_seed_same_scene_and_different_seeds_differ():
    a, b, c = generate_scene(11), generate_scene(11), generate_scene(12)
    for x, y in zip(_arrays(a), _arrays(b)):
        np.testing.assert_array_equal(x, y)
    assert a.agent_ids == b.agent_ids
    assert [e.element_id for e in a.map_elements] == [e.element_id for e in b.map_elements]
    for ea, eb in zip(a.map_elements, b.map_elements):
        np.testing.assert_array_equal(ea.points, eb.points)
    assert shapely.equals_exact(a.drivable, b.drivable, 0.0)
    assert a.metadata == b.metadata
    assert not (a.ego_xy.shape == c.ego_xy.shape and np.allclose(a.ego_xy, c.ego_xy))
    # batches: member i is reproducible from its recorded seed
    first = generate_scenes(3, seed=5)
    again = generate_scene(first[2].metadata.extra["seed"])
    np.testing.assert_array_equal(first[2].agent_xy, again.agent_xy)


def test_scenes_meet_the_contract(batch):
    layouts = set()
    for sc in batch:
        assert isinstance(sc, Scene)
        assert sc.metadata.source == "procedural" and sc.metadata.licence == "generated (Apache-2.0)"
        assert sc.dt == pytest.approx(0.1)
        np.testing.assert_allclose(np.diff(sc.timestamps), 0.1, atol=1e-9)
        assert CFG.duration[0] - 0.1 <= sc.timestamps[-1] <= CFG.duration[1] + 0.1
        assert sc.drivable.geom_type in ("Polygon", "MultiPolygon") and sc.drivable.is_valid
        classes = {e.cls for e in sc.map_elements}
        assert {MapClass.DIVIDER, MapClass.BOUNDARY} <= classes
        # invalid agent entries are zeroed, as the contract says
        assert not sc.agent_xy[~sc.agent_valid].any()
        layouts.add(sc.metadata.extra["layout"])
    assert layouts == {"straight", "curve", "four_way", "t_junction"}


def test_boundaries_are_the_rings_of_the_drivable_area(batch):
    sc = batch[0]
    rings = [e.points for e in sc.map_elements if e.cls == MapClass.BOUNDARY]
    polys = getattr(sc.drivable, "geoms", [sc.drivable])
    assert len(rings) == sum(1 + len(p.interiors) for p in polys)
    outline = shapely.boundary(sc.drivable)
    for r in rings:
        # every vertex lies on the outline and the ring closes without repeating its first point
        assert shapely.distance(shapely.multipoints(r), outline) < 1e-6
        assert len(r) >= 3 and not np.allclose(r[0], r[-1])


# ----------------------------------------------------------------------------------------------
# Where things drive
# ----------------------------------------------------------------------------------------------


def test_ego_and_vehicles_stay_on_the_drivable_area(batch):
    veh_in, veh_total = 0, 0
    for sc in batch:
        c = _footprint_centres(sc)
        inside = shapely.contains_xy(sc.drivable, c[:, 0], c[:, 1])
        assert inside.mean() >= 0.99, sc.metadata.scene_id
        veh = np.isin(sc.agent_cls, [AgentClass.VEHICLE, AgentClass.CYCLIST])
        xy = sc.agent_xy[veh][sc.agent_valid[veh]]
        veh_in += int(shapely.contains_xy(sc.drivable, xy[:, 0], xy[:, 1]).sum())
        veh_total += len(xy)
    assert veh_total > 1000 and veh_in / veh_total >= 0.99


def test_moving_vehicles_rarely_overlap(batch):
    frames, overlapping = 0, 0
    for sc in batch:
        moving = np.array([i.startswith(("vehicle:", "cyclist:")) for i in sc.agent_ids], dtype=bool)
        c = _footprint_centres(sc)
        for t in range(0, sc.num_frames, 5):
            idx = np.flatnonzero(moving & sc.agent_valid[:, t])
            corners = box_corners(
                sc.agent_xy[idx, t, 0], sc.agent_xy[idx, t, 1], sc.agent_yaw[idx, t], sc.agent_size[idx, 0], sc.agent_size[idx, 1]
            )
            ego = box_corners(c[t, 0], c[t, 1], sc.ego_yaw[t], EGO_LENGTH, EGO_WIDTH)
            polys = shapely.polygons(np.concatenate([corners, ego[None]]))
            pairs = shapely.STRtree(polys).query(polys, predicate="intersects")
            overlapping += bool((pairs[0] < pairs[1]).any())
            frames += 1
    assert overlapping / frames <= 0.01


def test_traffic_does_not_run_into_pedestrians(batch):
    frames = hits = ego_hits = 0
    for sc in batch:
        c = _footprint_centres(sc)
        ped = np.flatnonzero(sc.agent_cls == AgentClass.PEDESTRIAN)
        moving = np.flatnonzero(np.array([i.startswith(("vehicle:", "cyclist:")) for i in sc.agent_ids], dtype=bool))
        for t in range(0, sc.num_frames, 2):
            p = ped[sc.agent_valid[ped, t]]
            if not len(p):
                continue
            m = moving[sc.agent_valid[moving, t]]
            peds = shapely.polygons(
                box_corners(sc.agent_xy[p, t, 0], sc.agent_xy[p, t, 1], sc.agent_yaw[p, t], sc.agent_size[p, 0], sc.agent_size[p, 1])
            )
            cars = shapely.polygons(
                box_corners(sc.agent_xy[m, t, 0], sc.agent_xy[m, t, 1], sc.agent_yaw[m, t], sc.agent_size[m, 0], sc.agent_size[m, 1])
            )
            ego = shapely.Polygon(box_corners(c[t, 0], c[t, 1], sc.ego_yaw[t], EGO_LENGTH, EGO_WIDTH))
            frames += 1
            hits += bool(len(shapely.STRtree(cars).query(peds, predicate="intersects")[0]))
            ego_hits += bool(shapely.intersects(ego, peds).any())
    assert frames > 100
    assert ego_hits == 0  # the expert always yields
    assert hits / frames <= 0.01


def test_velocities_match_positions(batch):
    errs = []
    for sc in batch[:10]:
        both = sc.agent_valid[:, 1:] & sc.agent_valid[:, :-1]
        fd = np.diff(sc.agent_xy, axis=1) / sc.dt
        mid = 0.5 * (sc.agent_vel[:, 1:] + sc.agent_vel[:, :-1])
        errs.append(np.linalg.norm(fd - mid, axis=-1)[both])
    errs = np.concatenate(errs)
    assert np.quantile(errs, 0.99) < 0.3  # m/s: chord vs tangent on bends, IDM steps
    # and the ego's speed is what its positions say
    sc = batch[0]
    assert np.all(np.linalg.norm(np.diff(sc.ego_xy, axis=0), axis=1) / sc.dt <= CFG.ego_speed[1] + 0.2)


def test_expert_drives_comfortably(batch):
    lateral, decel = [], []
    for sc in batch:
        speed = np.linalg.norm(np.gradient(sc.ego_xy, sc.dt, axis=0), axis=1)
        lateral.append((speed * np.abs(np.gradient(np.unwrap(sc.ego_yaw), sc.dt))).max())
        decel.append(np.gradient(speed, sc.dt).min())
    # bends within the lateral bound; braking for leads, signals and pedestrians stays gentle
    assert max(lateral) <= 1.05 * CFG.ego_idm.lateral_accel
    assert min(decel) >= -2 * CFG.ego_idm.comfort_decel
    assert np.median(lateral) >= 0.5 * CFG.ego_idm.lateral_accel  # and it does drive bends


def test_agents_appear_and_disappear(batch):
    appear = disappear = 0
    for sc in batch:
        v = sc.agent_valid
        appear += int((~v[:, 0] & v.any(axis=1)).sum())
        disappear += int((~v[:, -1] & v.any(axis=1)).sum())
    assert appear > 0 and disappear > 0
    kinds = {i.split(":")[0] for sc in batch for i in sc.agent_ids}
    assert kinds == {"vehicle", "cyclist", "pedestrian", "parked"}
    cls_of = {
        "vehicle": AgentClass.VEHICLE,
        "cyclist": AgentClass.CYCLIST,
        "pedestrian": AgentClass.PEDESTRIAN,
        "parked": AgentClass.VEHICLE,
    }
    for sc in batch:
        assert [cls_of[i.split(":")[0]] for i in sc.agent_ids] == sc.agent_cls.tolist()


# ----------------------------------------------------------------------------------------------
# Layout parameters
# ----------------------------------------------------------------------------------------------


def _ego_path_radii(sc: Scene, spacing: float = 1.0, span: int = 3) -> np.ndarray:
    """Radius of the circle through ego path points ``span`` m apart, along the driven path."""
    seg = np.linalg.norm(np.diff(sc.ego_xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    p = densify(sc.ego_xy[keep], spacing)
    a, b, c = p[: -2 * span], p[span:-span], p[2 * span :]
    ab, bc, ca = (np.linalg.norm(x - y, axis=1) for x, y in ((a, b), (b, c), (c, a)))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    return ab * bc * ca / np.maximum(2 * cross, 1e-12)


def test_sharp_curve_radius_is_what_the_ego_drives():
    cfg = replace(
        CFG, layout_probs=(0, 1, 0, 0), sharp_curve_prob=1.0, sharp_radius=(8.0, 9.0), lanes_per_direction=(1, 1), duration=(16.0, 16.0)
    )
    seen = 0
    for seed in range(6):
        sc = generate_scene(seed, cfg)
        info = sc.metadata.extra
        assert 8.0 <= info["curve_radius_min"] <= 9.0
        r = _ego_path_radii(sc)
        if (r < 50).sum() < 5:  # the ego did not reach the bend in this scene
            continue
        seen += 1
        assert r.min() >= 0.97 * cfg.curve_radius[0]
        assert r.min() == pytest.approx(info["ego_lane_radius"], rel=0.03)
        # the expert slows for the bend: lateral acceleration stays at its comfort bound
        speed = np.linalg.norm(np.gradient(sc.ego_xy, sc.dt, axis=0), axis=1)
        lateral = speed * np.abs(np.gradient(np.unwrap(sc.ego_yaw), sc.dt))
        assert lateral.max() <= 1.05 * cfg.ego_idm.lateral_accel
        assert lateral.max() >= 0.8 * cfg.ego_idm.lateral_accel  # ... and uses it, not crawling
        assert np.gradient(speed, sc.dt).min() >= -cfg.ego_idm.max_decel
    assert seen >= 4


def test_curve_radii_stay_in_range_and_sharp_ones_are_common():
    cfg = replace(CFG, layout_probs=(0, 1, 0, 0))
    lo, hi, sharp, double = [], [], 0, 0
    for seed in range(60):
        sc = generate_scene(seed, replace(cfg, duration=(10.0, 10.0)))
        info = sc.metadata.extra
        lo.append(info["curve_radius_min"])
        hi.append(info["curve_radius_max"])
        sharp += info["curve_radius_min"] <= 30.0
        bends = info["bends"]
        double += len(bends) == 2
        # the road never turns back onto itself, so its surface is one valid polygon
        assert abs(sum(b["sign"] * b["angle_deg"] for b in bends)) <= cfg.max_total_turn_deg + 1e-9
        assert sc.drivable.geom_type == "Polygon" and sc.drivable.is_valid
    assert min(lo) >= cfg.curve_radius[0] and max(hi) <= cfg.curve_radius[1]
    assert sharp >= 20 and max(hi) > 60.0 and 10 <= double <= 35


def test_intersections_have_crosswalks_on_every_arm():
    for layout in ("four_way", "t_junction"):
        probs = (0, 0, 1, 0) if layout == "four_way" else (0, 0, 0, 1)
        for seed in range(4):
            sc = generate_scene(seed, replace(CFG, layout_probs=probs, duration=(10.0, 10.0)))
            info = sc.metadata.extra
            assert info["layout"] == layout and len(info["arms"]) == (4 if layout == "four_way" else 3)
            crossings = [e for e in sc.map_elements if e.cls == MapClass.PED_CROSSING]
            assert len(crossings) == len(info["arms"]) and all(e.closed and len(e.points) == 4 for e in crossings)
            centre = np.asarray(info["world_offset"])
            reach = max(info["box_half_extent"]) + CFG.crosswalk_gap[1] + CFG.crosswalk_depth[1]
            for e in crossings:
                assert np.linalg.norm(e.points.mean(0) - centre) <= reach
                assert shapely.Polygon(e.points).intersects(sc.drivable)


def test_lane_widths_in_range_measured_between_dividers():
    cfg = replace(CFG, layout_probs=(1, 0, 0, 0), lanes_per_direction=(2, 3), duration=(10.0, 10.0))
    widths = []
    for seed in range(8):
        sc = generate_scene(seed, cfg)
        els = {e.element_id: e.points for e in sc.map_elements}
        road = shapely.LineString(els["road_divider:solid:road"])
        lane1 = els["lane_divider:dashed:road:f1"]
        mid = lane1[len(lane1) // 2]
        w = shapely.distance(shapely.Point(mid), road)
        assert w == pytest.approx(sc.metadata.extra["lane_width"], abs=1e-6)
        widths.append(w)
    assert min(widths) >= CFG.lane_width[0] and max(widths) <= CFG.lane_width[1]
    assert max(widths) - min(widths) > 0.3  # the range is sampled, not a constant


# ----------------------------------------------------------------------------------------------
# Commands
# ----------------------------------------------------------------------------------------------


def _circle_scene(sign: float, radius: float = 12.0, speed: float = 5.0, frames: int = 101) -> Scene:
    t = np.arange(frames) * 0.1
    if sign == 0:
        xy = np.stack([speed * t, np.zeros_like(t)], -1)
        yaw = np.zeros_like(t)
    else:
        ang = speed * t / radius
        xy = np.stack([radius * np.sin(ang), sign * radius * (1 - np.cos(ang))], -1)
        yaw = sign * ang
    z = np.zeros((0, frames))
    return Scene(
        t,
        xy,
        yaw,
        [],
        np.zeros(0, np.int64),
        np.zeros((0, frames, 2)),
        z,
        np.zeros((0, 2)),
        np.zeros((0, frames, 2)),
        z.astype(bool),
        [],
        None,
        SceneMetadata("test", "c", "test"),
    )


def test_command_histogram_on_hand_built_paths():
    n = len(range(0, 101 - 30, 5))
    assert command_histogram([_circle_scene(+1)]) == {Command.RIGHT: 0, Command.LEFT: n, Command.STRAIGHT: 0}
    assert command_histogram([_circle_scene(-1)]) == {Command.RIGHT: n, Command.LEFT: 0, Command.STRAIGHT: 0}
    assert command_histogram([_circle_scene(0), _circle_scene(0)]) == {Command.RIGHT: 0, Command.LEFT: 0, Command.STRAIGHT: 2 * n}
    assert sum(command_histogram([_circle_scene(0, frames=30)]).values()) == 0  # no complete future


def test_all_commands_occur(batch):
    hist = command_histogram(batch)
    total = sum(hist.values())
    assert all(hist[c] / total >= 0.08 for c in Command), hist


# ----------------------------------------------------------------------------------------------
# Car following and yielding on hand-built roads
# ----------------------------------------------------------------------------------------------


def _one_lane(length: float = 400.0, crosswalks=()) -> RoadNetwork:
    pts = densify(np.array([[0.0, 0.0], [length, 0.0]]), 0.5)
    return RoadNetwork([Lane(pts, 3.5)], {}, [0], list(crosswalks), [], [shapely.box(0, -1.75, length, 1.75)], [], (0,), 0.0)


def _ego(s0: float, speed: float) -> VehicleSpec:
    return VehicleSpec((0,), s0, speed, speed, EGO_LENGTH, EGO_WIDTH, CFG.ego_idm, center_offset=EGO_CENTER_OFFSET, persistent=True)


def test_car_following_keeps_a_positive_gap_behind_a_slow_leader():
    idm = IDMParams()
    specs = [VehicleSpec((0,), 90.0, 3.0, 3.0, 4.5, 1.8, idm)]
    specs += [VehicleSpec((0,), 70.0 - 14.0 * k, 13.0, 13.0, 4.5, 1.8, idm) for k in range(4)]
    times = np.arange(300) * 0.1
    tr = simulate(_one_lane(), specs, times, CFG)
    followers = tr.gap[1:]
    assert np.isfinite(followers).all() and followers.min() > 0.5
    assert np.isinf(tr.gap[0]).all()  # nobody ahead of the leader
    assert np.all(np.diff(tr.s[1:], axis=0) < 0)  # order is kept
    np.testing.assert_allclose(tr.speed[1:, -1], 3.0, atol=0.3)  # platoon settles at the leader's speed
    # equilibrium IDM gap at v = 3 m/s: s0 + v T (free-road term ~0 for v << v0)
    assert tr.gap[1:, -1].mean() == pytest.approx(idm.min_gap + 3.0 * idm.time_headway, rel=0.3)


def test_ego_stops_behind_a_stopped_lead_vehicle():
    stopped = VehicleSpec((0,), 80.0, 0.0, 0.0, 4.5, 1.8, IDMParams())
    times = np.arange(200) * 0.1
    tr = simulate(_one_lane(), [_ego(10.0, 10.0), stopped], times, CFG)
    assert tr.speed[0, -1] < 0.05
    assert np.all(tr.s[1] == 80.0)  # the lead never moves
    assert 0.0 < tr.gap[0, -1] <= CFG.ego_idm.min_gap + 1.0
    assert tr.gap[0].min() > 0.0
    acc = np.diff(tr.speed[0]) / 0.1
    assert acc.min() >= -CFG.ego_idm.max_decel - 1e-9
    # it slows early: the speed falls smoothly, not only in the last metres
    assert tr.speed[0, np.searchsorted(tr.s[0], 50.0)] < 9.0


def _crossing_at(x: float, appear: float, speed: float):
    """A crosswalk across the hand-built lane at ``x`` and one pedestrian who reaches its kerb at
    ``appear`` s and walks across (1 m off the road each side) at ``speed`` m/s."""
    cw = Crosswalk(np.array([x, 0.0]), np.array([0.0, 1.0]), 3.0, 1.5)
    plan = PedestrianPlan(
        np.array([0]), np.array([[x, -4.0]]), np.array([[0.0, 1.0]]), np.array([speed]), np.array([8.0]), np.array([appear])
    )
    return cw, plan


def test_ego_yields_to_a_walking_pedestrian():
    cw, plan = _crossing_at(60.0, appear=0.0, speed=0.5)  # on the crossing for 16 s
    times = np.arange(240) * 0.1
    tr = simulate(_one_lane(crosswalks=[cw]), [_ego(0.0, 8.0)], times, CFG, peds=plan)
    ped = tr.peds
    walking = np.linalg.norm(ped.velocity[0], axis=-1) > 0
    assert walking[0]  # the ego was far enough away: the pedestrian set off at once
    front = tr.s[0] + EGO_CENTER_OFFSET + EGO_LENGTH / 2
    # waited before the crossing until the pedestrian had cleared its path (y = 0) by 2 m
    in_the_way = ped.valid[0] & (ped.xy[0, :, 1] < CFG.ped_clear_distance)
    assert front[in_the_way].max() <= cw.center[0] - cw.half_depth
    assert tr.speed[0][in_the_way].min() < 0.1  # it came to a stop
    assert front[-1] > cw.center[0] + 5.0  # and drives on afterwards
    np.testing.assert_allclose(ped.xy[0, ped.valid[0]][-1], [60.0, 4.0], atol=0.1)


def test_pedestrian_waits_for_an_approaching_car():
    cw, plan = _crossing_at(60.0, appear=0.0, speed=1.2)
    times = np.arange(120) * 0.1
    tr = simulate(_one_lane(crosswalks=[cw]), [_ego(30.0, 10.0)], times, CFG, peds=plan)
    walking = np.linalg.norm(tr.peds.velocity[0], axis=-1) > 0
    rear = tr.s[0] + EGO_CENTER_OFFSET - EGO_LENGTH / 2
    started = int(np.argmax(walking))
    assert walking.any() and rear[started] > cw.center[0]  # only once the car was past the crossing
    assert tr.speed[0].min() > 9.0  # the car never had to brake
    assert np.allclose(tr.peds.xy[0, :started], [60.0, -4.0])  # standing at the kerb meanwhile


def test_signal_phases_follow_the_plan():
    plan = SignalPlan(order=(1, 0), start=0.0, green=8.0, all_red=2.0)
    g = plan.green_arms(np.array([0.0, 7.9, 8.5, 10.0, 17.9, 19.0, 20.0, -1.0]), 2)
    expected = [[False, True], [False, True], [False, False], [True, False], [True, False], [False, False], [False, True], [False, False]]
    np.testing.assert_array_equal(g, expected)


def test_ego_waits_at_a_red_stop_line_then_goes():
    net = _one_lane()
    net.lanes[0].arm, net.lanes[0].stop_s = 0, 60.0
    net.num_arms = 2
    plan = SignalPlan(order=(1, 0), start=0.0, green=8.0, all_red=2.0)  # arm 0 green from 10 s
    times = np.arange(160) * 0.1
    tr = simulate(net, [_ego(20.0, 8.0)], times, CFG, signals=plan)
    front = tr.s[0] + EGO_CENTER_OFFSET + EGO_LENGTH / 2
    red = times < 10.0
    assert front[red].max() <= 60.0
    assert tr.speed[0, np.searchsorted(times, 9.9)] < 0.1
    assert front[-1] > 70.0


def test_vehicles_spawning_together_enter_one_after_another():
    idm = IDMParams()
    # arrivals from standstill at half their length along the lane: the first to enter sits
    # behind the others, so only a check alongside (not just ahead) keeps them apart
    lengths = [3.8, 4.2, 4.6]
    specs = [VehicleSpec((0,), n / 2, 0.0, 10.0, n, 1.8, idm, spawn_time=0.3) for n in lengths]
    tr = simulate(_one_lane(), specs, np.arange(200) * 0.1, CFG)
    first = [int(np.argmax(a)) for a in tr.active]
    assert len(set(first)) == 3 and all(a.any() for a in tr.active)
    both = tr.active[:, None, :] & tr.active[None, :, :]
    apart = np.abs(tr.s[:, None, :] - tr.s[None, :, :]) >= 4.6  # never two boxes in one place
    assert np.all(apart | ~both | np.eye(3, dtype=bool)[..., None])


def test_routes_must_name_lanes_of_the_network():
    with pytest.raises(ContractError, match="VehicleSpec.route"):
        simulate(_one_lane(), [VehicleSpec((3,), 0.0, 1.0, 1.0, 4.0, 1.8)], np.arange(5) * 0.1, CFG)


def test_bad_config_is_a_one_line_error():
    with pytest.raises(ConfigError, match="lane_width"):
        ProceduralConfig(lane_width=(3.8, 2.8))
    with pytest.raises(ConfigError, match="layout_probs"):
        ProceduralConfig(layout_probs=(0, 0, 0, 0))
