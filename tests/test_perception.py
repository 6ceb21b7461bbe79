"""Perception raster: pixel mapping, occlusion shadows, no future, determinism, presets."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from test_samples import make_scene, parked
from uncad.errors import ConfigError
from uncad.sim.perception import Channel, PerceptionConfig, ego_to_raster, raster_to_ego, render_raster

IDEAL = PerceptionConfig.ideal()
FRAME = 10  # ego at world x = 5 (5 m/s from x = 0), yaw 0


def rows_for(x_lo: float, x_hi: float) -> slice:
    """Raster rows whose centres lie at x in [x_lo, x_hi] (row 0 is the front)."""
    r = ego_to_raster(np.array([[x_hi, 0.0], [x_lo, 0.0]]))[:, 0]
    return slice(int(np.ceil(r[0])), int(np.floor(r[1])) + 1)


def test_pixel_mapping_round_trip_and_orientation():
    assert IDEAL.shape == (8, 120, 60)
    np.testing.assert_allclose(raster_to_ego(np.array([0, 0])), [29.75, 14.75])  # front-left pixel centre
    np.testing.assert_allclose(raster_to_ego(np.array([119, 59])), [-29.75, -14.75])
    xy = np.random.default_rng(0).uniform(-30, 30, (50, 2))
    np.testing.assert_allclose(raster_to_ego(ego_to_raster(xy)), xy, atol=1e-12)
    # An agent box at (10, -5) occupies the pixel ego_to_raster says, and nothing at (10, +5).
    scene = make_scene(agents=[parked(15.0, -5.0)], dividers_y=())
    r = render_raster(scene, FRAME, IDEAL)
    i, j = np.round(ego_to_raster(np.array([10.0, -5.0]))).astype(int)
    i2, j2 = np.round(ego_to_raster(np.array([10.0, 5.0]))).astype(int)
    assert r[Channel.AGENTS_T0, i, j] == 1.0 and r[Channel.AGENTS_T0, i2, j2] == 0.0
    # 4.5 x 2 m box = 36 pixels at 0.5 m, up to the one-pixel outline of the rasteriser.
    assert 36 <= r[Channel.AGENTS_T0].sum() <= 60


def test_straight_divider_lights_expected_column():
    scene = make_scene(dividers_y=(3.5,))
    r = render_raster(scene, FRAME, IDEAL)
    div = r[Channel.DIVIDER]
    col = ego_to_raster(np.array([0.0, 3.5]))[1]  # 22.5: between columns 22 and 23
    lit = div.sum(0)
    assert set(np.flatnonzero(lit)) <= {int(np.floor(col)), int(np.ceil(col))}
    assert (div[:, int(np.floor(col)) : int(np.ceil(col)) + 1].max(1) == 1).all()  # every row lit
    # The drivable layer covers |y| <= 7 (columns 16..43) across the whole length.
    drv = r[Channel.DRIVABLE]
    assert drv[:, 17:43].min() == 1.0 and drv[:, :15].max() == 0.0 and drv[:, 45:].max() == 0.0


def test_occlusion_shadow_hides_map_and_agents_behind_only():
    # A car at ego-frame (10, 2) between the ego and the divider at y = 3.5; a second car at
    # (25, 5) sits inside its shadow; a third at (-15, -3) is behind the ego, in the open.
    agents = [parked(15.0, 2.0), parked(30.0, 5.0), parked(-10.0, -3.0)]
    scene = make_scene(agents=agents, dividers_y=(3.5,))
    cfg = PerceptionConfig.ideal(occlusion=True)
    r = render_raster(scene, FRAME, cfg)
    div = r[Channel.DIVIDER][:, 22:24].max(1)
    assert div[rows_for(14.0, 29.0)].max() == 0.0  # behind the car: hidden
    assert div[rows_for(-29.0, 6.0)].min() == 1.0  # beside and behind the ego: seen
    assert r[Channel.VISIBILITY][rows_for(14.0, 29.0), 22:24].max() == 0.0
    assert r[Channel.VISIBILITY][rows_for(-29.0, 6.0), 22:24].min() == 1.0
    now = r[Channel.AGENTS_T0]
    at = lambda x, y: now[tuple(np.round(ego_to_raster(np.array([x, y]))).astype(int))]  # noqa: E731
    assert at(10.0, 2.0) == 1.0  # the occluder itself is seen
    assert at(25.0, 5.0) == 0.0  # hidden behind it
    assert at(-15.0, -3.0) == 1.0
    # Without occlusion everything is there.
    r0 = render_raster(scene, FRAME, IDEAL)
    assert r0[Channel.DIVIDER][:, 22:24].max(1).min() == 1.0
    assert r0[Channel.AGENTS_T0][tuple(np.round(ego_to_raster(np.array([25.0, 5.0]))).astype(int))] == 1.0


def test_raster_never_shows_the_future():
    frames = 61
    future_only = np.zeros(frames, bool)
    future_only[FRAME + 1 :] = True
    past_only = np.zeros(frames, bool)
    past_only[: FRAME - 4] = True  # last seen 0.5 s ago (frame 5)
    scene = make_scene(agents=[parked(20.0, 0.0, valid=future_only), parked(20.0, -3.5, valid=past_only)], dividers_y=())
    r = render_raster(scene, FRAME, IDEAL)
    i, j = np.round(ego_to_raster(np.array([15.0, 0.0]))).astype(int)
    for ch in (Channel.AGENTS_T0, Channel.AGENTS_T05, Channel.AGENTS_T10):
        assert r[ch, i, j] == 0.0
    i, j = np.round(ego_to_raster(np.array([15.0, -3.5]))).astype(int)
    assert r[Channel.AGENTS_T0, i, j] == 0.0 and r[Channel.AGENTS_T05, i, j] == 1.0 and r[Channel.AGENTS_T10, i, j] == 1.0
    # Changing only the future changes nothing.
    moved = make_scene(agents=[parked(5.0, 0.0, valid=future_only), parked(20.0, -3.5, valid=past_only)], dividers_y=())
    np.testing.assert_array_equal(
        render_raster(moved, FRAME, PerceptionConfig(preset="night"), np.random.default_rng(3)),
        render_raster(scene, FRAME, PerceptionConfig(preset="night"), np.random.default_rng(3)),
    )


def test_deterministic_per_seed():
    scene = make_scene(agents=[parked(15.0, 2.0)])
    cfg = PerceptionConfig(preset="rain")
    a = render_raster(scene, FRAME, cfg, np.random.default_rng(7))
    b = render_raster(scene, FRAME, cfg, np.random.default_rng(7))
    c = render_raster(scene, FRAME, cfg, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.float32 and a.min() >= 0.0 and a.max() <= 1.0


def test_presets_degrade_monotonically():
    scene = make_scene(dividers_y=(0.0, 3.5, -3.5, 7.0, -7.0))
    truth = render_raster(scene, FRAME, IDEAL)[Channel.DIVIDER] > 0.5
    recovered = {}
    for preset in ("clear", "rain", "night"):
        cfg = PerceptionConfig(preset=preset)
        # A divider pixel counts as recovered when the degraded layer is > 0.5 within one pixel
        # (the simulated misalignment moves lines by a fraction of a pixel).
        vals = [
            cv2.dilate(render_raster(scene, FRAME, cfg, np.random.default_rng(s))[Channel.DIVIDER], np.ones((3, 3)))[truth]
            for s in range(8)
        ]
        recovered[preset] = float(np.mean([(v > 0.5).mean() for v in vals]))
    assert recovered["clear"] > recovered["rain"] > recovered["night"]
    assert recovered["clear"] > 0.8  # clear weather still shows most of the map


def test_misalignment_shifts_the_map_rigidly():
    scene = make_scene(dividers_y=(3.5,))
    centres = []
    for seed in range(10):
        r = render_raster(scene, FRAME, PerceptionConfig.ideal(shift_std_m=1.0), np.random.default_rng(seed))
        cols = np.flatnonzero(r[Channel.DIVIDER].sum(0))
        # A pure shift keeps a line along x a line along x: at most two adjacent columns.
        assert len(cols) >= 1 and cols.max() - cols.min() <= 1
        centres.append(cols.mean())
    assert np.std(centres) > 0.5  # a 1 m std shift moves it by ~2 pixels
    # Without misalignment the divider stays on its columns.
    r = render_raster(scene, FRAME, IDEAL, np.random.default_rng(0))
    assert set(np.flatnonzero(r[Channel.DIVIDER].sum(0))) <= {22, 23}


def test_bad_config():
    with pytest.raises(ConfigError, match="preset"):
        PerceptionConfig(preset="fog")
    with pytest.raises(ConfigError, match="dropout"):
        PerceptionConfig(dropout=1.5)
    with pytest.raises(ConfigError, match="resolution"):
        PerceptionConfig(resolution=0.0)


def test_ideal_raster_agrees_with_the_sample_targets_on_real_data():
    # The raster and the GT vectors come from the same map: with degradations off, every GT map
    # point and agent centre of real samples lands on (or next to) a lit pixel of its layer.
    from uncad.data.samples import SampleConfig, build_samples
    from uncad.data.splits import load_scenes

    for scene in load_scenes("real-val"):
        for s in build_samples(scene, SampleConfig(), IDEAL)[0][::4]:
            t = s.targets
            for cls, ch in ((0, Channel.DIVIDER), (1, Channel.PED_CROSSING), (2, Channel.BOUNDARY)):
                pts = t.map_points[t.map_cls == cls].reshape(-1, 2)
                if not len(pts):
                    continue
                lit = cv2.dilate(s.inputs.raster[ch], np.ones((3, 3)))
                rc = np.clip(np.round(ego_to_raster(pts)).astype(int), 0, [119, 59])
                assert lit[rc[:, 0], rc[:, 1]].min() == 1.0, (s.meta.sample_id, ch.name)
            if len(t.agent_boxes):
                rc = np.clip(np.round(ego_to_raster(t.agent_boxes[:, :2])).astype(int), 0, [119, 59])
                assert s.inputs.raster[Channel.AGENTS_T0][rc[:, 0], rc[:, 1]].min() == 1.0, s.meta.sample_id
