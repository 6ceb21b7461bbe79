"""Closed-loop simulation: vehicle model, controller, agents and metrics on hand-built scenes whose
answers follow from geometry, plus a real-data rollout and the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
import torch

from uncad import closed_loop as cl
from uncad.errors import ContractError, DataError
from uncad.geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, world_to_local
from uncad.scene import AgentClass, MapClass, MapElement, Scene, SceneMetadata
from uncad.sim.perception import Channel, PerceptionConfig, ego_to_raster, render_raster

DT = 0.1
LANE_Y = -1.75  # right-lane centre of a 7 m two-lane road along +x
ROAD_HALF = 3.5
TOL = cl.MetricConfig().offroad_tolerance


def road_scene(frames=100, speed=10.0, heading=0.0, start=(-10.0, LANE_Y), agents=(), road=(-60.0, 400.0), radius=None, name="road"):
    """A straight two-lane road (or, with ``radius``, the ego driving a circle) and a logged ego at
    constant speed; frame 10 (the default start frame) is at ``start + 10 * dt * speed``.

    agents: tuples (cls, xy [T, 2], yaw [T], (length, width)).
    """
    t = np.arange(frames) * DT
    if radius is None:
        d = np.array([math.cos(heading), math.sin(heading)])
        xy = np.asarray(start) + speed * t[:, None] * d
        yaw = np.full(frames, heading)
        drivable = shapely.box(road[0], -ROAD_HALF, road[1], ROAD_HALF)
    else:  # counter-clockwise circle around (0, radius), starting at the origin heading +x
        th = speed * t / radius
        xy = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)
        yaw = th
        drivable = shapely.Point(0, radius).buffer(radius + 4.0).difference(shapely.Point(0, radius).buffer(radius - 4.0))
    a = len(agents)
    axy = np.zeros((a, frames, 2))
    ayaw = np.zeros((a, frames))
    size = np.zeros((a, 2))
    cls = np.zeros(a, np.int64)
    for i, (c, p, y, s) in enumerate(agents):
        cls[i], axy[i], ayaw[i], size[i] = int(c), p, y, s
    vel = np.gradient(axy, DT, axis=1) if frames > 1 and a else np.zeros((a, frames, 2))
    elements = (
        [
            MapElement(MapClass.BOUNDARY, np.array([[road[0], ROAD_HALF], [road[1], ROAD_HALF]])),
            MapElement(MapClass.BOUNDARY, np.array([[road[0], -ROAD_HALF], [road[1], -ROAD_HALF]])),
            MapElement(MapClass.DIVIDER, np.array([[road[0], 0.0], [road[1], 0.0]])),
        ]
        if radius is None
        else []
    )
    return Scene(
        t,
        xy,
        yaw,
        [f"a{i}" for i in range(a)],
        cls,
        axy,
        ayaw,
        size,
        vel,
        np.ones((a, frames), bool),
        elements,
        drivable,
        SceneMetadata("test", name, "test"),
    )


class LaneCentrePolicy:
    """Scripted: points on the right-lane centre ahead of the ego's projection, at ``speed``."""

    def __init__(self, speed=10.0):
        self.speed = speed

    def __call__(self, inputs, contexts):
        out = []
        for c in contexts:
            x = c.pose[0] + self.speed * 0.5 * np.arange(1, 7)
            out.append(world_to_local(np.stack([x, np.full(6, LANE_Y)], -1), c.pose[:2], float(c.pose[2])))
        return cl.PlannerOutput(traj=np.stack(out).astype(np.float32))


class StraightPolicy:
    """Scripted and blind: straight ahead in the ego frame at ``speed`` (or the current speed)."""

    def __init__(self, speed=None, lateral=0.0):
        self.speed, self.lateral = speed, lateral

    def __call__(self, inputs, contexts):
        out = []
        for c in contexts:
            v = c.speed if self.speed is None else self.speed
            s = v * 0.5 * np.arange(1, 7)
            out.append(np.stack([s, self.lateral * (np.arange(1, 7) / 6) ** 2], -1))
        return cl.PlannerOutput(traj=np.stack(out).astype(np.float32))


# ----------------------------------------------------------------------------------------------
# Vehicle model and controller
# ----------------------------------------------------------------------------------------------


def test_bicycle_constant_steer_traces_the_known_circle():
    vc = cl.VehicleConfig()
    delta, v = 0.2, 5.0
    radius = vc.wheelbase / math.tan(delta)
    period = 2 * math.pi * radius / v
    n = int(round(period / DT))
    state = np.array([0.0, 0.0, 0.0, v])
    pts = [state]
    for _ in range(n):
        state = cl.bicycle_step(state, 0.0, delta, DT, vc)
        pts.append(state)
    pts = np.array(pts)
    # Every position on the circle of radius L / tan(delta) centred at (0, R); yaw = distance / R.
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1] - radius), radius, atol=1e-9)
    np.testing.assert_allclose(np.unwrap(pts[:, 2]), v * DT * np.arange(n + 1) / radius, atol=1e-9)
    # Exact arc integration: one long step lands where ten short ones do.
    one = cl.bicycle_step(np.array([1.0, 2.0, 0.3, v]), 0.0, delta, 1.0, vc)
    ten = np.array([1.0, 2.0, 0.3, v])
    for _ in range(10):
        ten = cl.bicycle_step(ten, 0.0, delta, 0.1, vc)
    np.testing.assert_allclose(one, ten, atol=1e-9)


def test_bicycle_brakes_to_a_stop_without_reversing_and_clips_limits():
    vc = cl.VehicleConfig()
    s = cl.bicycle_step(np.array([[0.0, 0.0, 0.0, 1.0]]), np.array([-6.0]), np.array([0.0]), 1.0, vc)[0]
    assert s[3] == 0.0 and s[0] == pytest.approx(1.0 / (2 * 6.0))  # v^2 / 2a, then standing still
    s = cl.bicycle_step(np.array([0.0, 0.0, 0.0, 0.0]), 100.0, 5.0, 1.0, vc)  # limits clip accel and steer
    assert s[3] == pytest.approx(vc.max_accel)
    assert s[2] == pytest.approx(math.tan(vc.max_steer) / vc.wheelbase * 0.5 * vc.max_accel)


@pytest.mark.parametrize("radius", [None, 25.0])
def test_controller_tracks_a_straight_and_a_curved_reference(radius):
    scene = road_scene(frames=80, speed=8.0, radius=radius, name=f"track-{radius}")
    roll = cl.simulate(scene, cl.LogReplayPolicy())
    err = np.linalg.norm(roll.ego[:, :2] - scene.ego_xy[roll.frames], axis=1)
    assert err.max() < (0.05 if radius is None else 0.3)
    assert np.abs(roll.ego[10:, 3] - 8.0).max() < 0.3
    m = cl.scene_metrics(scene, roll)
    assert m["drivable_compliance"] == 1.0 and m["progress"] > 0.98 and m["comfort_ok"] == 1.0


def test_commands_come_from_the_expert_route_ahead_of_the_simulated_ego():
    from uncad.scene import Command

    left = cl.simulate(road_scene(frames=80, speed=8.0, radius=25.0), cl.LogReplayPolicy())
    full = left.plan_frames + 30 < 80  # plans with 3 s of route left: 24 m of a 25 m arc ends ~10 m left
    assert full.sum() >= 4 and set(left.commands[full].tolist()) == {int(Command.LEFT)}
    straight = cl.simulate(road_scene(frames=60), StraightPolicy())
    assert set(straight.commands.tolist()) == {int(Command.STRAIGHT)}
    # The expert moves to the left lane and stops there at x = 5 m; an ego driving straight on at
    # 10 m/s first sees the route ending 3.5 m to its left (LEFT), then passes it: the route's
    # points then lie behind it and the command is STRAIGHT, not a turn back towards them.
    scene = road_scene(frames=60)
    xy = scene.ego_xy.copy()
    xy[:, 1] = np.interp(xy[:, 0], [0.0, 5.0], [LANE_Y, -LANE_Y])
    xy[15:] = xy[15]
    scene = Scene(**{**scene.__dict__, "ego_xy": xy})
    passed = cl.simulate(scene, StraightPolicy(speed=10.0))
    x_at_plan = passed.ego[passed.plan_frames - passed.frames[0], 0]
    assert passed.commands[0] == int(Command.LEFT)
    assert set(passed.commands[x_at_plan > 5.0 + 1.0].tolist()) == {int(Command.STRAIGHT)}


def test_plans_that_turn_back_are_cut_and_the_car_stops_instead_of_reversing():
    traj = np.array(
        [
            [[1.0, 0.0], [2.0, 0.0], [1.5, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0]],
            [[-1.0, 0.0], [-2.0, 0.0], [-3.0, 0.0], [-4.0, 0.0], [-5.0, 0.0], [-6.0, 0.0]],
            [[1.0, 0.0], [2.0, 1.0], [2.0, 2.0], [1.0, 3.0], [0.0, 3.0], [-1.0, 3.0]],
        ]
    )  # last: a U-turn
    cut = cl.forward_plan(traj)
    np.testing.assert_array_equal(cut[0], [[1, 0], [2, 0], [2, 0], [2, 0], [2, 0], [2, 0]])
    np.testing.assert_array_equal(cut[1], np.zeros((6, 2)))  # backwards from the start: stand still
    np.testing.assert_array_equal(cut[2], traj[2])  # 45-degree steps are a turn, not a reversal

    class Backwards:  # a stopped expert the ego overshoots: the plan points behind it
        def __call__(self, inputs, contexts):
            return cl.PlannerOutput(
                traj=np.tile(np.linspace(-0.5, -3.0, 6)[:, None] * [1.0, 0.0], (len(contexts), 1, 1)).astype(np.float32)
            )

    roll = cl.simulate(road_scene(frames=60), Backwards())
    assert roll.ego[-1, 3] == 0.0 and roll.ego[:, 3].max() <= 10.0 + 1e-9  # it brakes, never speeds up
    assert np.all(np.diff(roll.ego[:, 0]) >= -1e-9)  # and never moves backwards


# ----------------------------------------------------------------------------------------------
# Hand-built scenes with known outcomes
# ----------------------------------------------------------------------------------------------


def test_lane_centre_policy_stays_on_road_and_progresses():
    scene = road_scene()
    roll = cl.simulate(scene, LaneCentrePolicy())
    assert np.abs(roll.ego[:, 1] - LANE_Y).max() < 0.05
    m = cl.scene_metrics(scene, roll)
    assert m["drivable_compliance"] == 1.0 and m["offroad_seconds"] == 0.0
    assert m["progress"] > 0.98 and m["collisions"] == 0 and m["ttc_ok"] == 1.0 and m["comfort_ok"] == 1.0
    assert m["score"] == pytest.approx((5 * m["progress"] + 5 + 2) / 12)
    assert m["distance"] == pytest.approx(10.0 * roll.seconds, rel=0.02)


def test_policy_that_stops_makes_no_progress():
    roll = cl.simulate(road_scene(), StraightPolicy(speed=0.0))
    m = cl.scene_metrics(road_scene(), roll)
    # Braking from 10 m/s at 6 m/s^2 behind a 0.3 s actuator lag covers ~8 + ~3 m of the expert's 89 m.
    assert 0.05 < m["progress"] < 0.15
    assert m["comfort_ok"] == 0.0 and m["min_lon_accel"] < cl.MetricConfig().min_lon_accel  # a hard stop


def test_car_driving_into_a_wall_collides_at_the_frame_geometry_predicts():
    wall_x, wall_len = 60.0, 1.0
    frames = 100
    wall = (AgentClass.OTHER, np.tile([wall_x, 0.0], (frames, 1)), np.zeros(frames), (wall_len, 2 * ROAD_HALF))
    scene = road_scene(frames=frames, agents=[wall])
    roll = cl.simulate(scene, StraightPolicy(speed=10.0))
    m = cl.scene_metrics(scene, roll)
    # The reference point moves 1 m per frame from x = 0 at frame 10; the front bumper is
    # offset + length / 2 ahead of it and first touches the wall's near face at:
    front = EGO_CENTER_OFFSET + EGO_LENGTH / 2
    expected = 10 + math.ceil(wall_x - wall_len / 2 - front)
    assert [e["frame"] for e in m["events"]] == [expected]
    ev = m["events"][0]
    assert ev["at_fault"] and ev["static"]
    assert m["no_at_fault_collision"] == cl.MetricConfig().static_multiplier
    # TTC (1 s at constant velocity, 10 m) fires from the frame the wall is 10 m away until contact.
    first_ttc = 10 + math.ceil(wall_x - wall_len / 2 - front - 10.0 - 1e-9)
    assert m["ttc_frames"][0] == first_ttc and m["ttc_ok"] == 0.0
    assert m["score"] <= cl.MetricConfig().static_multiplier


def test_car_leaving_the_road_goes_off_road_at_the_frame_geometry_predicts():
    heading = math.radians(10)
    scene = road_scene(heading=heading, start=(-10 * math.cos(heading), LANE_Y - 10 * math.sin(heading)))
    roll = cl.simulate(scene, StraightPolicy(speed=10.0))
    # Straight plan along the ego's heading: the front-left corner crosses y = 3.5 + tolerance.
    c, s = math.cos(heading), math.sin(heading)
    front = EGO_CENTER_OFFSET + EGO_LENGTH / 2
    y_corner0 = LANE_Y + front * s + EGO_WIDTH / 2 * c
    expected = 10 + math.ceil((ROAD_HALF + TOL - y_corner0) / (1.0 * s))
    m = cl.scene_metrics(scene, roll)
    assert m["offroad_frames"][0] == expected
    assert m["drivable_compliance"] == 0.0 and m["score"] == 0.0
    assert m["offroad_seconds"] == pytest.approx(DT * (roll.frames[-1] - expected + 1))
    assert m["offroad_metres"] == pytest.approx(1.0 * (roll.frames[-1] - expected + 1), rel=1e-6)


def test_each_metric_term_alone_gives_its_column_and_the_terms_give_the_score():
    from uncad.metrics import closed_loop as mcl

    frames = 100
    wall = (AgentClass.OTHER, np.tile([60.0, 0.0], (frames, 1)), np.zeros(frames), (1.0, 2 * ROAD_HALF))
    scene = road_scene(frames=frames, agents=[wall], heading=math.radians(3))
    roll = cl.simulate(scene, StraightPolicy(speed=10.0))
    for sc in (scene, Scene(**{**scene.__dict__, "drivable": None})):  # the second: DAC not scored
        row = cl.scene_metrics(sc, roll)
        nc, dac, ep = mcl.no_collision(sc, roll), mcl.drivable_compliance(sc, roll), mcl.ego_progress(sc, roll)
        ttc, c = mcl.time_to_collision(sc, roll), mcl.comfort(sc, roll)
        assert [t.name for t in (nc, dac, ep, ttc, c)] == ["NC", "DAC", "EP", "TTC", "C"]
        assert (nc.value, nc.events, nc.at_fault) == (row["no_at_fault_collision"], row["events"], row["at_fault_collisions"])
        np.testing.assert_equal(
            [dac.value, dac.offroad_seconds, dac.offroad_metres],
            [row["drivable_compliance"], row["offroad_seconds"], row["offroad_metres"]],
        )
        assert roll.frames[dac.offroad].tolist() == row["offroad_frames"] and roll.frames[ttc.violations].tolist() == row["ttc_frames"]
        assert (ep.value, ttc.value, ttc.seconds, c.value) == (
            row["progress"],
            row["ttc_ok"],
            row["ttc_violation_seconds"],
            row["comfort_ok"],
        )
        assert c.max_lon_accel == row["max_lon_accel"] and c.max_abs_lat_accel == row["max_abs_lat_accel"]
        assert mcl.closed_loop_score(nc.value, dac.value, ep.value, ttc.value, c.value) == row["score"]
    # The wall is static and hit at fault (NC 0.5), the drift to the left leaves the road, TTC fires.
    assert nc.value == 0.5 and ttc.value == 0.0 and math.isnan(dac.value)
    assert cl.scene_metrics(scene, roll)["drivable_compliance"] == 0.0
    assert row["score"] == pytest.approx(0.5 * (5 * ep.value + 5 * 0.0 + 2 * c.value) / 12)  # a NaN DAC counts as 1
    assert cl.aggregate is mcl.aggregate_closed_loop


def _oncoming_on_a_curve(lane_radius, phi, frames=60, radius=12.0, speed=6.0):
    """The ego drives a left curve (radius 12 m, 6 m/s); a car comes the other way at 6 m/s on a
    concentric circle of ``lane_radius``, starting ``phi`` radians ahead along it."""
    th = phi - speed * np.arange(frames) * DT / lane_radius
    xy = np.stack([lane_radius * np.sin(th), radius - lane_radius * np.cos(th)], -1)
    car = (AgentClass.VEHICLE, xy, th + np.pi, (4.5, 1.9))
    return road_scene(frames=frames, speed=speed, radius=radius, agents=[car], name=f"oncoming-{lane_radius}-{phi}")


@pytest.mark.parametrize("lane_radius", [15.5, 8.5])  # the lane outside / inside the ego's, 3.5 m away
def test_ttc_follows_the_curve_so_oncoming_traffic_in_its_own_lane_is_no_violation(lane_radius):
    for phi in (1.0, 2.0):
        scene = _oncoming_on_a_curve(lane_radius, phi)
        roll = cl.simulate(scene, cl.LogReplayPolicy())
        m = cl.scene_metrics(scene, roll)
        assert m["ttc_ok"] == 1.0 and m["collisions"] == 0, (lane_radius, phi)
        # Straight-line extrapolation (no steering, no yaw rate) would have flagged these.
        straight = cl.Rollout(**{**roll.__dict__, "steer": np.zeros_like(roll.steer)})
        if phi == 1.0 and lane_radius == 8.5 or phi == 2.0 and lane_radius == 15.5:
            assert cl.scene_metrics(scene, straight, cl.MetricConfig(ttc_max_yaw_rate=0.0))["ttc_ok"] == 0.0
    # In the ego's own lane the same car is a head-on conflict: TTC fires before the contact.
    scene = _oncoming_on_a_curve(12.0, 2.0)
    m = cl.scene_metrics(scene, cl.simulate(scene, cl.LogReplayPolicy()))
    assert m["collisions"] == 1 and m["events"][0]["at_fault"] and m["ttc_frames"][0] < m["events"][0]["frame"]


def _follower_scene():
    frames = 80
    t = np.arange(frames) * DT
    follower = (AgentClass.VEHICLE, np.stack([-40.0 + 10.0 * t, np.full(frames, LANE_Y)], -1), np.zeros(frames), (4.5, 1.9))
    return road_scene(frames=frames, agents=[follower], name="follow")


def test_replayed_follower_rear_ends_a_stopping_ego_not_at_fault():
    scene = _follower_scene()
    m = cl.scene_metrics(scene, cl.simulate(scene, StraightPolicy(speed=0.0)))
    assert m["collisions"] == 1 and m["at_fault_collisions"] == 0 and m["no_at_fault_collision"] == 1.0


def test_reactive_follower_keeps_its_distance():
    scene = _follower_scene()
    roll = cl.simulate(scene, StraightPolicy(speed=0.0), cl.ClosedLoopConfig(reactive=True))
    m = cl.scene_metrics(scene, roll)
    assert m["collisions"] == 0
    gap = roll.ego[-1, 0] + EGO_CENTER_OFFSET - EGO_LENGTH / 2 - (roll.agent_xy[0, -1, 0] + 4.5 / 2)
    assert gap >= cl.ReactiveConfig().idm.min_gap * 0.5
    assert roll.agent_xy[0, -1, 0] < scene.agent_xy[0, -1, 0] - 20  # it fell behind its log
    # Not blocked (the ego drives on at the log speed): it replays its log exactly.
    free = cl.simulate(scene, LaneCentrePolicy(speed=10.0), cl.ClosedLoopConfig(reactive=True))
    np.testing.assert_allclose(free.agent_xy[0], scene.agent_xy[0, free.frames], atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Learned planner, determinism, real data, CLI
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_policy():
    from uncad.model.registry import create_model

    torch.manual_seed(0)
    return cl.PlannerPolicy(create_model("vad_uncad_tiny"))


def test_same_seed_same_rollout_and_batching_is_per_scene(tiny_policy):
    torch.set_num_threads(1)
    frames = 50
    t = np.arange(frames) * DT
    car = (AgentClass.VEHICLE, np.stack([20.0 + 8.0 * t, np.full(frames, 1.75)], -1), np.zeros(frames), (4.5, 1.9))
    scenes = [road_scene(frames=frames, agents=[car], name="s0"), road_scene(frames=40, speed=6.0, name="s1")]
    cfg = cl.ClosedLoopConfig(seed=3)
    a = cl.simulate_many(scenes, tiny_policy, cfg)
    b = cl.simulate_many(scenes, tiny_policy, cfg)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.ego, y.ego)
        np.testing.assert_array_equal(x.plans, y.plans)
    assert len(a[0].frames) == 40 and len(a[1].frames) == 30  # each scene runs to its own end
    assert len(a[0].plan_frames) == 8 and a[0].plans.shape == (8, 6, 2)
    other = cl.simulate(scenes[0], tiny_policy, cl.ClosedLoopConfig(seed=4))
    assert not np.array_equal(other.plans, a[0].plans)  # the perception noise follows the seed


def test_rasters_are_rendered_from_the_simulated_pose(tiny_policy):
    seen = []

    class Spy:
        def __call__(self, inputs, contexts):
            seen.append((inputs.raster.numpy().copy(), inputs.ego_history.numpy().copy(), contexts[0].pose.copy()))
            return StraightPolicy(lateral=3.0)(inputs, contexts)

    scene = road_scene(frames=40)
    ideal = PerceptionConfig(shift_std_m=0.0, rot_std_rad=0.0, dropout=0.0, clutter_rate=0.0, noise_std=0.0, range_decay_m=0.0)
    cl.simulate(scene, Spy(), cl.ClosedLoopConfig(perception=ideal))

    for (_, _, prev), (raster, history, pose) in zip(seen[:-1], seen[1:]):
        # The left road edge y = +3.5 (world) seen at its ego-frame offset from the simulated pose.
        edge = world_to_local(np.array([[pose[0] + 5.0, ROAD_HALF]]), pose[:2], float(pose[2]))
        r, c = np.round(ego_to_raster(edge)[0]).astype(int)
        assert raster[0, Channel.BOUNDARY, r - 1 : r + 2, c - 1 : c + 2].max() > 0.5
        # The newest history point is the simulated pose of the previous plan, 0.5 s ago.
        np.testing.assert_allclose(history[0, -1], world_to_local(prev[:2], pose[:2], float(pose[2])), atol=1e-4)
    assert seen[-1][2][1] > LANE_Y + 1.0  # the policy steered left: the poses are the simulated ones


def test_memory_rasters_come_from_the_simulated_past():
    # With temporal memory (PerceptionConfig.memory_seconds) the first plan's raster, whose past is
    # the log, is the raster a sample of that frame gets; later ones fuse the simulated poses' views.
    t = np.arange(60) * DT
    car = (AgentClass.VEHICLE, np.stack([25.0 + 10.0 * t, np.full(60, 1.75)], -1), np.zeros(60), (4.5, 1.9))
    scene = road_scene(frames=60, agents=[car])
    cfg = PerceptionConfig.ideal(occlusion=True, memory_seconds=(1.0, 2.0))
    seen = []

    class Spy:
        def __call__(self, inputs, contexts):
            seen.append((contexts[0].frame, inputs.raster.numpy()[0].copy()))
            return StraightPolicy(lateral=2.0)(inputs, contexts)

    cl.simulate(scene, Spy(), cl.ClosedLoopConfig(perception=cfg, start_frame=20))
    f0, first = seen[0]
    np.testing.assert_array_equal(first, render_raster(scene, f0, cfg))
    f, later = seen[3]
    assert not np.array_equal(later, render_raster(scene, f, cfg))  # the simulated ego left the log's path


def test_log_replay_on_real_data_stays_on_road(tiny_policy):
    from uncad.data.splits import load_scenes

    scene = load_scenes("real-val")[0]
    roll = cl.simulate(scene, cl.LogReplayPolicy(), cl.ClosedLoopConfig(seconds=8.0))
    err = np.linalg.norm(roll.ego[:, :2] - scene.ego_xy[roll.frames], axis=1)
    assert err.max() < 1.5
    m = cl.scene_metrics(scene, roll)
    assert m["drivable_compliance"] == 1.0 and m["at_fault_collisions"] == 0 and m["progress"] > 0.95
    # The learned (untrained) planner runs on the same scene and produces a full report row.
    row = cl.scene_metrics(scene, cl.simulate(scene, tiny_policy, cl.ClosedLoopConfig(seconds=2.0)))
    assert set(cl.METRIC_COLUMNS) <= set(row) and 0.0 <= row["score"] <= 1.0


def test_report_rows_name_the_log_of_a_windowed_scene():
    # real-train cuts nuScenes scene-0103 into three scenes: each row says its log, so a paired
    # bootstrap blocks them as one (uncad.metrics.compare.paired_closed_loop).
    from uncad.data.splits import load_scenes

    scenes = [s for s in load_scenes("real-train") if s.metadata.scene_id.startswith("scene-0103")]
    assert len(scenes) == 3
    rows = [cl.scene_metrics(s, cl.simulate(s, cl.LogReplayPolicy(), cl.ClosedLoopConfig(seconds=2.0))) for s in scenes]
    assert len({r["scene_id"] for r in rows}) == 3 and {r["log"] for r in rows} == {"scene-0103"}


def test_too_short_scene_is_a_one_line_data_error():
    with pytest.raises(DataError, match="num_frames"):
        cl.simulate(road_scene(frames=11), StraightPolicy())


def test_cli_writes_report_and_pictures(tmp_path, tiny_policy):
    from uncad import checkpoint as ck
    from uncad.cli import main
    from uncad.data.real import save_project_scene

    (tmp_path / "data").mkdir()
    save_project_scene(road_scene(frames=40, name="cli"), tmp_path / "data" / "cli.json")
    folder = ck.save_checkpoint(tmp_path / "ckpt", tiny_policy.planner, ck.ModelIdentity("vad_uncad_tiny", "vad", {}), step=1, epoch=0)
    out = tmp_path / "out"
    assert main(["closed-loop", str(folder), "--data", str(tmp_path / "data"), "--out", str(out), "--threads", "1"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [r["scene_id"] for r in report["scenes"]] == ["cli"] and report["aggregate"]["scenes"] == 1
    assert (out / "rollouts" / "cli.png").stat().st_size > 10_000
    assert "| **mean** |" in (out / "report.md").read_text()
    assert main(["closed-loop", str(tmp_path / "nope"), "--data", str(tmp_path / "data"), "--out", str(out)]) == 2
    # The same weights with the top-scored plan instead of UCAS.
    top = tmp_path / "top"
    assert (
        main(["closed-loop", str(folder), "--data", str(tmp_path / "data"), "--out", str(top), "--selection", "top", "--no-figures"]) == 0
    )
    top_report = json.loads((top / "report.json").read_text())
    assert top_report["model"] == "vad_uncad_tiny (selection: top)" and top_report["selection"]["rule"] == "top"
    assert report["selection"]["rule"] == "ucas" and report["selection"]["settings"] == {}
    assert top_report["aggregate"]["override_rate"] == 0.0  # the top score is never overridden
    # --versus drives the second checkpoint with the same --selection settings (each its own rule).
    pair = tmp_path / "pair"
    argv = ["closed-loop", str(folder), "--versus", str(folder), "--data", str(tmp_path / "data"), "--out", str(pair), "--no-figures"]
    assert main(argv + ["--selection", "lane_keep=1.0", "--seconds", "3"]) == 0
    for rep in (pair / "report.json", pair / "versus" / "report.json"):
        sel = json.loads(rep.read_text())["selection"]
        assert sel["rule"] == "ucas" and sel["settings"] == {"lane_keep": 1.0}, rep
    # --versus-selection changes it for the second one alone: the same weights with and without.
    assert (
        main(argv + ["--selection", "lane_keep=1.0", "--versus-selection", "lane_keep=0", "--seconds", "3", "--out", str(tmp_path / "p2")])
        == 0
    )
    assert json.loads((tmp_path / "p2" / "report.json").read_text())["selection"]["settings"] == {"lane_keep": 1.0}
    assert json.loads((tmp_path / "p2" / "versus" / "report.json").read_text())["selection"]["settings"] == {"lane_keep": 0.0}
    assert (
        main(
            [
                "closed-loop",
                str(folder),
                "--data",
                str(tmp_path / "data"),
                "--versus-selection",
                "lane_keep=0",
                "--out",
                str(tmp_path / "p3"),
            ]
        )
        == 2
    )


def _figure_titles(monkeypatch) -> list:
    """The overview titles of the figures saved from now on."""
    import matplotlib.figure

    seen, save = [], matplotlib.figure.Figure.savefig

    def spy(fig, *args, **kwargs):
        seen.append(fig.axes[0].get_title())
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    return seen


def test_rollout_figures_show_the_metrics_row_of_the_report(tmp_path, monkeypatch):
    # A stopping car: progress ~0.1, so without the progress weight the score is another one.
    scene = road_scene(frames=40, name="fig")
    cfg = cl.ClosedLoopConfig(metrics=cl.MetricConfig(weight_progress=0.0))
    titles = _figure_titles(monkeypatch)
    report = cl.evaluate_closed_loop([scene], StraightPolicy(speed=0.0), cfg, figures=tmp_path, title="stop")
    row = report["scenes"][0]
    roll = cl.simulate(scene, StraightPolicy(speed=0.0), cfg)
    default = cl.scene_metrics(scene, roll)
    assert f"{default['score']:.2f}" != f"{row['score']:.2f}"  # the figure used to show this one
    assert len(titles) == 1 and f"score {row['score']:.2f} progress {row['progress']:.2f}" in titles[0]
    assert (tmp_path / "fig.png").stat().st_size > 10_000
    # A row is drawn as given, and must be this rollout's row.
    cl.rollout_figure(scene, roll, tmp_path / "given.png", metrics={**row, "score": 0.123, "progress": 0.456, "offroad_seconds": 7.8})
    assert titles[-1].endswith("score 0.12 progress 0.46 off-road 7.8s")
    with pytest.raises(ContractError, match="scene 'fig'"):
        cl.rollout_figure(scene, roll, tmp_path / "x.png", metrics={**row, "scene_id": "other"})
    with pytest.raises(ContractError, match="missing events, offroad_frames"):
        cl.rollout_figure(
            scene, roll, tmp_path / "x.png", metrics={k: row[k] for k in ("scene_id", "score", "progress", "offroad_seconds")}
        )


def test_closed_loop_reexports_the_library_it_was_split_into():
    from uncad import viz_closed_loop
    from uncad.metrics import closed_loop as metrics
    from uncad.sim import agents, rollout, vehicle

    homes = {name: mod for mod in (vehicle, agents, rollout, metrics, viz_closed_loop) for name in mod.__all__}
    for name in cl.__all__:
        if name in homes:
            assert getattr(cl, name) is getattr(homes[name], name), name
    assert {"simulate", "scene_metrics", "bicycle_step", "ReactiveConfig", "rollout_figure", "METRIC_COLUMNS"} <= set(homes) & set(
        cl.__all__
    )
    assert cl.aggregate is metrics.aggregate_closed_loop
