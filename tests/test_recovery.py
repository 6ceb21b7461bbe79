"""Recovery views (uncad.data.recovery): the ego displaced sideways for its past and the current
frame, its future fading back to the logged path. Hand-built straight drives give the answer by
construction: a parallel history (2 s of it, for the raster memory), a future that rejoins the log
(half-way at 1.5 s, on it at 3 s); the displaced frame and every frame of the fade are samples with
their full future; windows that would put the ego into an agent, that stand still or that stop
during the fade are skipped; the spec keeps validation logs out of training tools."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from test_samples import IDEAL, make_scene, parked
from uncad.calibrate import fit_checkpoint
from uncad.data.recovery import RecoveryConfig, recovery_views
from uncad.data.samples import SampleConfig, build_samples
from uncad.data.splits import load_scenes
from uncad.errors import ConfigError


def _first_samples(scene):
    out = []
    for view in recovery_views(scene):
        samples, _ = build_samples(view, SampleConfig(), IDEAL)
        out.append((view, samples[0]))  # the displaced frame itself
    return out


def test_history_is_parallel_and_the_future_rejoins_the_log():
    scene = make_scene(frames=141, speed=6.0, heading=0.7, start=(50.0, -20.0))
    pairs = _first_samples(scene)
    assert len(pairs) >= 3
    offsets = [v.metadata.extra["recovery_offset"] for v, _ in pairs]
    assert all(0.5 <= abs(a) <= 1.5 for a in offsets) and len({np.sign(a) for a in offsets}) == 2
    for view, s in pairs:
        a = view.metadata.extra["recovery_offset"]
        assert s.meta.frame == 20  # 2 s of displaced past into the window
        np.testing.assert_allclose(s.inputs.ego_history[:, 1], 0.0, atol=1e-6)  # drove parallel to its path
        np.testing.assert_allclose(s.inputs.ego_history[:, 0], [-6.0, -3.0], atol=1e-6)
        fut = s.targets.ego_future
        assert s.targets.complete
        np.testing.assert_allclose(fut[-1, 1], -a, atol=1e-6)  # back on the logged path at 3 s
        np.testing.assert_allclose(fut[2, 1], -a / 2, atol=0.02)  # smoothstep half-way at 1.5 s
        np.testing.assert_allclose(fut[-1, 0], 18.0, atol=0.05)
        assert s.inputs.command == 2  # a lane-width correction is still STRAIGHT


def test_the_displaced_frame_and_the_fade_are_the_samples_each_with_its_full_future():
    scene = make_scene(frames=121, speed=6.0)
    view = recovery_views(scene)[0]
    a, t0 = view.metadata.extra["recovery_offset"], view.metadata.extra["recovery_frame"]
    assert view.num_frames == 20 + 30 + 30 + 1  # 2 s lead, 3 s fade, 3 s future of its last frame
    samples, _ = build_samples(view, SampleConfig(), IDEAL)
    assert [s.meta.frame for s in samples] == list(range(20, 51, 5))  # the displaced frame, then every 0.5 s of the fade
    assert all(s.targets.complete for s in samples)
    lo = t0 - 20
    for s in samples:  # each sample's future ends 3 s later, where the fade has brought the ego back onto the log
        end = s.meta.frame + 30
        np.testing.assert_allclose(view.ego_xy[end], scene.ego_xy[lo + end], atol=1e-9)
        np.testing.assert_allclose(
            np.linalg.norm(s.targets.ego_future[-1]), np.linalg.norm(view.ego_xy[end] - view.ego_xy[s.meta.frame]), atol=1e-3
        )
    np.testing.assert_allclose(view.ego_xy[:21, 1] - scene.ego_xy[t0 - 20 : t0 + 1, 1], a, atol=1e-9)  # 2 s parallel


def test_a_car_that_stops_during_the_fade_is_skipped():
    scene = make_scene(frames=121, speed=6.0)
    v = np.clip(6.0 - np.maximum(np.arange(121) - 40, 0) * 0.1, 0.0, None)  # brakes at 1 m/s^2 from frame 40
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    stopping = dataclasses.replace(scene, ego_xy=np.stack([x, np.zeros(121)], -1))
    frames = lambda **kw: [w.metadata.extra["recovery_frame"] for w in recovery_views(stopping, RecoveryConfig(min_travel=0.0, **kw))]  # noqa: E731
    assert frames() == [20, 40, 60]  # the fade of frame 80 runs down to a standstill (below 1 m/s after frame 90)
    assert frames(min_speed=0.0) == [20, 40, 60, 80]


def test_windows_into_agents_or_standing_are_skipped_and_ids_are_stable():
    # Long parked trucks 2.2 m either side of the path: any displacement of >= 0.5 m touches one.
    walls = [parked(40.0, y, frames=101, size=(100.0, 2.0)) for y in (2.2, -2.2)]
    assert recovery_views(make_scene(frames=101, agents=walls)) == []
    assert recovery_views(make_scene(frames=101, speed=0.5), RecoveryConfig(min_speed=0.0)) == []  # 1.5 m in 3 s: below min_travel
    a = recovery_views(make_scene(frames=101, scene_id="s1"))
    b = recovery_views(make_scene(frames=101, scene_id="s1"))
    assert [v.metadata.scene_id for v in a] == [f"s1~rec{k}" for k in range(len(a))] and len(a) > 0
    assert [v.metadata.extra["recovery_offset"] for v in a] == [v.metadata.extra["recovery_offset"] for v in b]
    # the map and the other agents stay as logged, cut to the window
    base = make_scene(frames=101, scene_id="s2", agents=[parked(60.0, 5.5, frames=101)])
    view = recovery_views(base)[0]
    lo = view.metadata.extra["recovery_frame"] - 20
    assert len(view.map_elements) == len(base.map_elements) and view.drivable.equals(base.drivable)
    np.testing.assert_array_equal(view.agent_xy, base.agent_xy[:, lo : lo + view.num_frames])
    np.testing.assert_array_equal(view.timestamps, base.timestamps[lo : lo + view.num_frames])


def test_agent_check_uses_each_box_orientation():
    """A 10 x 2 m truck parked across the road (yaw 90 deg), its centre 7 m to the left: it reaches
    2 m from the path. An ego displaced 1.5 m left (left edge 2.45 m) touches it, one 0.5 m left
    (1.45 m) does not; turned to 90 deg itself, the ego's 4.1 m length reaches it from 0.5 m. A
    check that sized the truck along the ego's axes would see 6 m of clearance in every case."""
    from uncad.data.recovery import _touches_agent
    from uncad.geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH

    truck = parked(20.0, 7.0, frames=101, size=(10.0, 2.0), yaw=np.full(101, np.pi / 2))
    scene = make_scene(frames=101, agents=[truck], heading=0.6, start=(30.0, -5.0))
    c, s = np.cos(0.6), np.sin(0.6)

    def touches(lat: float, yaw: float = 0.0) -> bool:
        along = 20.0 - EGO_CENTER_OFFSET * np.cos(yaw)  # footprint centre level with the truck
        p = np.array([[30.0 + c * along - s * lat, -5.0 + s * along + c * lat]])
        return _touches_agent(scene, p, np.array([0.6 + yaw]), np.array([0]))

    assert EGO_WIDTH / 2 + 1.5 > 2.0 > EGO_WIDTH / 2 + 0.5 and EGO_LENGTH / 2 + 0.5 > 2.0
    assert touches(1.5) and not touches(0.5) and not touches(-1.5)
    assert touches(0.5, yaw=np.pi / 2)
    # the same truck marked invalid at that frame (its box is still where it was) touches nothing
    gone = dataclasses.replace(scene, agent_valid=np.zeros_like(scene.agent_valid))
    assert not _touches_agent(gone, *_pose(scene, c, s, 1.5))
    # A 2 x 2 m box turned 45 deg off the ego's front-left corner: both of the ego's axes see the
    # two boxes overlap, but the box's own diagonal axis separates them (1.8 / sqrt 2 = 1.27 m > 1 m).
    corner = np.array([EGO_LENGTH / 2 + 0.9, EGO_WIDTH / 2 + 0.9])
    for gap, hit in ((0.0, False), (-0.6, True)):  # pulled 0.6 m closer on both axes, the corner is inside
        diamond = parked(*(corner + gap), frames=101, size=(2.0, 2.0), yaw=np.full(101, np.pi / 4))
        d_scene = make_scene(frames=101, agents=[diamond])
        assert _touches_agent(d_scene, np.array([[-EGO_CENTER_OFFSET, 0.0]]), np.zeros(1), np.array([0])) is hit


def _pose(scene, c, s, lat):
    """Arguments of _touches_agent for an ego 20 m along the rotated road of the truck test, ``lat`` to its left."""
    from uncad.geometry import EGO_CENTER_OFFSET

    along = 20.0 - EGO_CENTER_OFFSET
    return np.array([[30.0 + c * along - s * lat, -5.0 + s * along + c * lat]]), np.array([0.6]), np.array([0])


def test_spec_and_config_errors():
    with pytest.raises(ConfigError, match="recover:SPEC"):
        load_scenes("recover:")
    with pytest.raises(ConfigError, match="recover:SPEC"):
        load_scenes("recover:recover:real-train")
    with pytest.raises(ConfigError, match="evaluation split"):
        fit_checkpoint("checkpoints/vad_uncad", data="recover:views:real-val")
    with pytest.raises(ConfigError, match="offset_min"):
        RecoveryConfig(offset_min=2.0, offset_max=1.0)
    with pytest.raises(ConfigError, match="min_speed"):
        RecoveryConfig(min_speed=-1.0)


def test_real_train_recovery_views_stay_in_the_training_logs():
    train = {s.metadata.extra.get("log", s.metadata.scene_id) for s in load_scenes("real-train")}
    views = load_scenes("recover:real-train")
    assert views and {v.metadata.extra["log"] for v in views} <= train


def test_a_bad_sample_window_is_one_line_naming_the_field():
    from uncad.errors import DataError
    from uncad.scene import SceneMetadata

    scene = make_scene(frames=61)
    bad = dataclasses.replace(
        scene, metadata=SceneMetadata(source="toy", scene_id="toy", licence="generated", extra={"sample_frames": "all"})
    )
    with pytest.raises(DataError, match="sample_frames"):
        build_samples(bad, SampleConfig(), IDEAL)


def test_a_vehicle_view_of_a_recovery_window_samples_its_own_frames():
    """sample_frames name frames of the displaced ego's window; a vehicle view of that window
    (views:recover:SPEC) starts at another frame, so it must not inherit them."""
    from uncad.data.views import vehicle_views

    window = recovery_views(
        make_scene(
            frames=121,
            speed=6.0,
            agents=[dict(xy=np.stack([np.arange(121) * 0.6 + 10.0, np.full(121, 3.5)], -1), valid=np.ones(121, bool))],
        )
    )[0]
    assert "sample_frames" in window.metadata.extra
    views = vehicle_views(window)
    assert views and all("sample_frames" not in v.metadata.extra for v in views)
