"""Sample builder: hand-built scenes whose samples are known by construction, then real data."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from uncad.data.samples import SKIP_HISTORY, SKIP_NO_FUTURE, SampleConfig, build_samples
from uncad.errors import ConfigError, DataError
from uncad.scene import AgentClass, Command, MapClass, MapElement, Scene, SceneMetadata
from uncad.sim.perception import PerceptionConfig

IDEAL = PerceptionConfig.ideal()


def make_scene(
    frames: int = 61,
    speed: float = 5.0,
    heading: float = 0.0,
    start=(0.0, 0.0),
    agents: list | None = None,
    dividers_y=(0.0, 3.5, -3.5),
    road_half_width: float = 7.0,
    crossings: list | None = None,
    yaw_rate: float = 0.0,
    scene_id: str = "toy",
    ego_x0: float = 0.0,
) -> Scene:
    """A straight road along the world direction ``heading`` (dividers at lateral ``dividers_y``).

    The road frame starts at world ``start``; the ego starts at road x = ``ego_x0`` and drives along it at ``speed`` m/s (10 Hz), turning at
    ``yaw_rate`` rad/s. ``agents``: dicts with ``xy`` [T, 2] (road frame), ``valid`` [T], ``cls``,
    ``size``, optional ``yaw`` [T]. ``crossings``: [N, 2] outlines in the road frame.
    Coordinates are given in the road frame (x along the road) and rotated into the world.
    """
    dt = 0.1
    t = np.arange(frames) * dt
    c, s = np.cos(heading), np.sin(heading)
    rot = lambda p: np.stack([c * p[..., 0] - s * p[..., 1] + start[0], s * p[..., 0] + c * p[..., 1] + start[1]], -1)  # noqa: E731
    if yaw_rate:
        yaw_local = yaw_rate * t
        xy = np.zeros((frames, 2))
        for i in range(1, frames):
            xy[i] = xy[i - 1] + speed * dt * np.array([np.cos(yaw_local[i - 1]), np.sin(yaw_local[i - 1])])
    else:
        yaw_local = np.zeros(frames)
        xy = np.stack([speed * t, np.zeros(frames)], -1)
    xy = xy + [ego_x0, 0.0]
    agents = agents or []
    a = len(agents)
    axy = np.zeros((a, frames, 2))
    ayaw = np.zeros((a, frames))
    valid = np.zeros((a, frames), bool)
    for i, ag in enumerate(agents):
        axy[i] = rot(np.asarray(ag["xy"], float))
        ayaw[i] = np.asarray(ag.get("yaw", np.zeros(frames))) + heading
        valid[i] = ag["valid"]
    avel = np.gradient(axy, dt, axis=1) if frames > 1 else np.zeros_like(axy)
    axy[~valid] = 0.0
    avel[~valid] = 0.0
    elements = [MapElement(MapClass.DIVIDER, rot(np.array([[-200.0, y], [600.0, y]])), element_id=f"div{y}") for y in dividers_y]
    for k, poly in enumerate(crossings or []):
        elements.append(MapElement(MapClass.PED_CROSSING, rot(np.asarray(poly, float)), closed=True, element_id=f"cw{k}"))
    road = shapely.Polygon(
        rot(np.array([[-200.0, -road_half_width], [600.0, -road_half_width], [600.0, road_half_width], [-200.0, road_half_width]]))
    )
    return Scene(
        timestamps=t + 100.0,
        ego_xy=rot(xy),
        ego_yaw=yaw_local + heading,
        agent_ids=[f"a{i}" for i in range(a)],
        agent_cls=np.array([int(ag.get("cls", AgentClass.VEHICLE)) for ag in agents], dtype=np.int64),
        agent_xy=axy,
        agent_yaw=ayaw,
        agent_size=np.array([ag.get("size", (4.5, 2.0)) for ag in agents], dtype=float).reshape(a, 2),
        agent_vel=avel,
        agent_valid=valid,
        map_elements=elements,
        drivable=road,
        metadata=SceneMetadata(source="toy", scene_id=scene_id, licence="generated"),
    )


def parked(x, y, frames=61, valid=None, **kw):
    return dict(xy=np.tile([x, y], (frames, 1)), valid=np.ones(frames, bool) if valid is None else valid, **kw)


def test_sample_times_offsets_and_skips():
    scene = make_scene(frames=61)
    samples, report = build_samples(scene, SampleConfig(), IDEAL)
    frames = [s.meta.frame for s in samples]
    # Every 5 frames; the first two steps (frames 0, 5) lack 1 s of history; frame 60 has no future.
    assert frames == list(range(10, 60, 5))
    assert report.counts[SKIP_HISTORY] == 2 and report.counts[SKIP_NO_FUTURE] == 1
    assert report.total == 3
    complete = [s.targets.complete for s in samples]
    assert complete == [f + 30 <= 60 for f in frames]  # last valid index 60
    inc = samples[-1].targets  # frame 55: only step 1 (frame 60) exists
    assert inc.ego_future_mask.tolist() == [True] + [False] * 5
    assert np.all(inc.ego_future[1:] == 0)

    off, _ = build_samples(scene, SampleConfig(start_offset=3), IDEAL)
    assert [s.meta.frame for s in off] == list(range(13, 55, 5))  # 58 has no future frame


def test_ego_frame_history_future_and_command_in_rotated_world():
    # The same drive in a world rotated by 2 rad and shifted far away gives the same ego-frame sample.
    base = make_scene(speed=6.0)
    moved = make_scene(speed=6.0, heading=2.0, start=(1234.0, -987.0))
    for scene in (base, moved):
        s = build_samples(scene, SampleConfig(), IDEAL)[0][0]
        np.testing.assert_allclose(s.inputs.ego_history, [[-6.0, 0.0], [-3.0, 0.0]], atol=1e-4)
        np.testing.assert_allclose(s.targets.ego_future, np.stack([3.0 * np.arange(1, 7), np.zeros(6)], -1), atol=1e-4)
        np.testing.assert_allclose(s.targets.ego_future_yaw, 0.0, atol=1e-6)
        assert s.inputs.command == Command.STRAIGHT
    # A left turn (counter-clockwise) ends well to the left -> LEFT; mirrored -> RIGHT.
    left = build_samples(make_scene(speed=8.0, yaw_rate=0.5), SampleConfig(), IDEAL)[0][0]
    right = build_samples(make_scene(speed=8.0, yaw_rate=-0.5), SampleConfig(), IDEAL)[0][0]
    assert left.targets.ego_future[-1, 1] > 2 and left.inputs.command == Command.LEFT
    assert right.inputs.command == Command.RIGHT
    np.testing.assert_allclose(left.targets.ego_future_yaw[-1], 0.5 * 3.0, atol=1e-6)


def test_map_clipped_split_and_resampled():
    # A crossing straddling the front ROI edge (x = 30) and one fully inside.
    cw_in = [[10.0, -6.0], [13.0, -6.0], [13.0, 6.0], [10.0, 6.0]]
    cw_edge = [[71.0, -6.0], [75.0, -6.0], [75.0, 6.0], [71.0, 6.0]]  # ego at x = 5 at frame 10 -> local 66..70
    scene = make_scene(frames=120, crossings=[cw_in, cw_edge])
    s = build_samples(scene, SampleConfig(), IDEAL)[0][0]  # frame 10, ego at x = 5
    t = s.targets
    assert t.map_points.shape[1:] == (20, 2)
    assert np.all(np.abs(t.map_points[..., 0]) <= 30 + 1e-6) and np.all(np.abs(t.map_points[..., 1]) <= 15 + 1e-6)
    div = t.map_points[t.map_cls == MapClass.DIVIDER]
    # Three dividers, each clipped to x in [-30, 30] and resampled evenly (spacing 60 / 19).
    assert len(div) == 3
    np.testing.assert_allclose(np.sort(div[:, 0, 1]), [-3.5, 0.0, 3.5], atol=1e-5)
    np.testing.assert_allclose(np.abs(np.diff(div[..., 0], axis=1)), 60.0 / 19, atol=1e-4)
    # Boundaries come from the drivable rings (the scene has no BOUNDARY elements): y = +-7 lines.
    bd = t.map_points[t.map_cls == MapClass.BOUNDARY]
    assert len(bd) == 2
    np.testing.assert_allclose(np.sort(np.abs(bd[..., 1]).ravel()), 7.0, atol=1e-5)
    cw = t.map_points[t.map_cls == MapClass.PED_CROSSING]
    assert len(cw) == 1  # the far one lies beyond the ROI at frame 10
    np.testing.assert_allclose(cw[..., 0].min(), 5.0, atol=1e-5)  # world x 10 - ego x 5
    # 20 distinct points spread over the perimeter 2 * (3 + 12) = 30 m: 1.5 m apart, closed.
    closed = np.concatenate([cw[0], cw[0][:1]])
    np.testing.assert_allclose(np.linalg.norm(np.diff(closed, axis=0), axis=1), 1.5, atol=1e-4)
    # Later (ego at x = 44), the far crossing straddles x_local = 30 and is cut there.
    s2 = [x for x in build_samples(scene, SampleConfig(), IDEAL)[0] if x.meta.frame == 85][0]  # ego x = 42.5
    cw2 = s2.targets.map_points[s2.targets.map_cls == MapClass.PED_CROSSING]
    assert len(cw2) == 2  # the near one is now cut at the rear edge (local x -32.5 .. -29.5)
    cw2 = cw2[np.argsort(cw2[:, :, 0].max(1))][1:]
    np.testing.assert_allclose([cw2[0][:, 0].min(), cw2[0][:, 0].max()], [28.5, 30.0], atol=1e-4)


def test_divider_leaving_and_reentering_roi_is_split():
    # A divider that zig-zags out of the ROI (y = 20) and back gives two pieces.
    scene = make_scene(dividers_y=())
    zig = np.array([[-30.0, 5.0], [0.0, 5.0], [10.0, 20.0], [20.0, 5.0], [60.0, 5.0]]) + [5.0, 0.0]  # ego at x = 5
    scene = Scene(**{**scene.__dict__, "map_elements": [MapElement(MapClass.DIVIDER, zig)]})
    t = build_samples(scene, SampleConfig(), IDEAL)[0][0].targets
    div = t.map_points[t.map_cls == MapClass.DIVIDER]
    assert len(div) == 2
    assert np.all(div[..., 1] <= 15 + 1e-6)


def test_agents_roi_velocity_futures_and_obstacles():
    frames = 61
    late = np.zeros(frames, bool)
    late[20:] = True  # appears 1 s after frame 10
    far_valid = np.ones(frames, bool)
    agents = [
        parked(20.0, 3.5),  # inside the ROI at frame 10 (ego x = 5 -> local (15, 3.5))
        dict(xy=np.stack([10.0 + 10.0 * np.arange(frames) * 0.1, np.full(frames, -3.5)], -1), valid=np.ones(frames, bool)),  # moving 10 m/s
        parked(15.0, 20.0, valid=far_valid, cls=AgentClass.PEDESTRIAN, size=(0.6, 0.6)),  # outside the ROI (y = 20)
        parked(30.0, 0.0, valid=late),  # not present now, appears in the future
    ]
    scene = make_scene(agents=agents)
    t = build_samples(scene, SampleConfig(), IDEAL)[0][0].targets
    assert t.agent_boxes.shape == (2, 5)
    np.testing.assert_allclose(t.agent_boxes[0], [15.0, 3.5, 0.0, 4.5, 2.0], atol=1e-5)
    np.testing.assert_allclose(t.agent_vel[1], [10.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(t.agent_future[1, :, 0], 15.0 + 5.0 * np.arange(1, 7), atol=1e-4)  # 5 m per step, in the frame of now
    assert t.agent_future_mask.all()
    # Obstacles: all four agents in every future frame except the late one before frame 20.
    assert t.obstacle_boxes.shape[:2] == (6, 4)
    assert t.obstacle_mask.sum(1).tolist() == [3, 4, 4, 4, 4, 4]
    step2 = t.obstacle_boxes[1][t.obstacle_mask[1]]
    assert any(np.allclose(b[:2], [30.0 - 5.0, 0.0], atol=1e-4) for b in step2)  # late agent, in the frame of now
    assert set(t.obstacle_cls[t.obstacle_mask].tolist()) == {int(AgentClass.VEHICLE), int(AgentClass.PEDESTRIAN)}


def test_drivable_patch_and_gt_conflict():
    # Ego on the road: no conflict. Ego drifting off a narrow road (1 m/s sideways): conflict.
    on = build_samples(make_scene(), SampleConfig(), IDEAL)[0][0].targets
    assert not on.gt_conflict.any()
    assert on.drivable.bounds == pytest.approx((-51.2, -7.0, 51.2, 7.0), abs=1e-6)
    # A 2.2 m wide road: the 1.85 m footprint fits; at 2.0 m it still fits; a 1.8 m road never.
    fits = build_samples(make_scene(road_half_width=1.1), SampleConfig(), IDEAL)[0][0].targets
    assert not fits.gt_conflict.any()
    tight = build_samples(make_scene(road_half_width=0.9), SampleConfig(), IDEAL)[0][0].targets
    assert tight.gt_conflict.all()
    # Driving at 8 m/s towards the road's end at x = 600: at frame 10 the ego is at x = 583, so
    # step k is at 583 + 4k and the footprint front (+0.5 + 2.042 m) passes 600 from step 4 on.
    end = make_scene(ego_x0=575.0, speed=8.0)
    end_t = build_samples(end, SampleConfig(), IDEAL)[0][0].targets
    assert end_t.gt_conflict.tolist() == [False, False, False, True, True, True]


def test_gt_conflict_heading_aligned():
    # Driving diagonally across a 2.4 m road: the axis-aligned box would fit, the heading-aligned
    # footprint (yaw 0.8 rad) does not.
    scene = make_scene(road_half_width=1.2)
    yaw = np.full(scene.num_frames, 0.8)
    scene = Scene(**{**scene.__dict__, "ego_yaw": yaw})
    t = build_samples(scene, SampleConfig(), IDEAL)[0][0].targets
    assert t.gt_conflict.all()


def test_bad_config_and_rate():
    with pytest.raises(ConfigError, match="start_offset"):
        SampleConfig(start_offset=5)
    with pytest.raises(ConfigError, match="step_seconds"):
        SampleConfig(step_seconds=0.33)
    scene = make_scene()
    slow = Scene(**{**scene.__dict__, "dt": 0.5, "timestamps": scene.timestamps * 5})
    with pytest.raises(DataError, match="toy: dt: expected 0.1 s"):
        build_samples(slow, SampleConfig(), IDEAL)


def test_no_map_no_agents_no_drivable():
    scene = make_scene(dividers_y=())
    scene = Scene(**{**scene.__dict__, "drivable": None})
    samples, _ = build_samples(scene, SampleConfig(), IDEAL)
    t = samples[0].targets
    assert t.map_points.shape == (0, 20, 2) and t.agent_boxes.shape == (0, 5)
    assert t.drivable is None and not t.gt_conflict.any()
    assert t.obstacle_boxes.shape == (6, 0, 5)


# ---------------------------------------------------------------- real data (the shipped copies)


@pytest.fixture(scope="module")
def real_val_samples():
    from uncad.data.splits import load_samples

    return load_samples("real-val", SampleConfig(), PerceptionConfig(), seed=0)


def test_real_val_samples_obey_the_contract(real_val_samples):
    samples, report = real_val_samples
    assert {s.meta.source for s in samples} == {"av2", "scenarionet-nuscenes"}
    assert report.counts[SKIP_HISTORY] > 0  # the first second of every log
    for s in samples:
        t = s.targets
        assert s.inputs.raster.shape == (8, 120, 60) and s.inputs.ego_history.shape == (2, 2)
        assert t.map_points.shape[1:] == (20, 2)
        assert np.all(np.abs(t.map_points[..., 0]) <= 30 + 1e-3) and np.all(np.abs(t.map_points[..., 1]) <= 15 + 1e-3)
        assert np.all(np.abs(t.agent_boxes[:, 0]) <= 30) and np.all(np.abs(t.agent_boxes[:, 1]) <= 15)
        # Ego at the origin with yaw 0: the path passes through the origin between the last
        # history point and the first future point, heading along +x.
        if t.ego_future_mask[0] and np.linalg.norm(t.ego_future[0]) > 1.0:
            h, f = s.inputs.ego_history[-1].astype(float), t.ego_future[0].astype(float)
            assert np.linalg.norm(h) + np.linalg.norm(f) - np.linalg.norm(f - h) < 0.3
            assert f[0] > 0 and abs(t.ego_future_yaw[0]) < 0.5
        if t.drivable is not None and not t.drivable.is_empty:
            lo = np.array(t.drivable.bounds)
            assert np.all(np.abs(lo) <= 51.2 + 1e-6)
    classes = np.concatenate([s.targets.map_cls for s in samples])
    assert set(np.unique(classes)) == {0, 1, 2}
    agents = np.concatenate([s.targets.agent_cls for s in samples])
    assert {int(AgentClass.VEHICLE), int(AgentClass.PEDESTRIAN)} <= set(agents.tolist())
    assert sum(s.targets.complete for s in samples) > 0.8 * len(samples)
    assert all(s.targets.obstacle_mask.any() for s in samples if s.meta.source == "av2")


def test_arc_length_resampling_matches_shapely_interpolation():
    from uncad.data.samples import _resample_lines

    rng = np.random.default_rng(0)
    lines = [shapely.LineString(np.cumsum(rng.normal(size=(int(rng.integers(2, 9)), 2)), 0)) for _ in range(40)]
    lines.append(shapely.LineString([[0, 0], [0, 0], [1, 0], [1, 0], [3, 0]]))  # repeated points
    lines = np.array(lines, dtype=object)
    for closed, frac in ((False, np.linspace(0, 1, 20)), (True, np.linspace(0, 1, 21)[:-1])):
        ref = shapely.get_coordinates(shapely.line_interpolate_point(lines[:, None], frac[None], normalized=True).ravel()).reshape(
            len(lines), 20, 2
        )
        np.testing.assert_allclose(_resample_lines(lines, 20, closed), ref, atol=1e-9)
    np.testing.assert_allclose(_resample_lines(lines[-1:], 4, False)[0], [[0, 0], [1, 0], [2, 0], [3, 0]], atol=1e-12)
