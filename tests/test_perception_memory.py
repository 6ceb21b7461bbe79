"""Temporal memory of the sensor raster (PerceptionConfig.memory_seconds): the sensor's own past
views warped into the current frame and fused into the map channels. Hand-built scenes check the
warp (a static road seen from a moving ego lines up exactly), that memory recovers a boundary
hidden now but seen before, that it never shows what was never seen or what lies in the future,
and that an empty memory leaves the raster unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from test_samples import make_scene, parked
from uncad.errors import ConfigError
from uncad.sim.perception import Channel, PerceptionConfig, ego_to_raster, memory_views, render_layers, render_raster
from uncad.sim.perception import SceneLayers, agent_boxes_at, AGENT_CHANNEL_SECONDS, MAP_CHANNELS, MEMORY_CHANNELS, NUM_CHANNELS

FRAME = 30  # ego at world x = 15 (5 m/s from x = 0), yaw 0; 2 s ago at x = 5


def test_empty_memory_is_the_plain_raster():
    scene = make_scene(agents=[parked(25.0, 2.0)])
    cfg = PerceptionConfig()
    plain = render_layers(
        SceneLayers.from_scene(scene),
        scene.ego_xy[FRAME],
        float(scene.ego_yaw[FRAME]),
        [agent_boxes_at(scene, FRAME, s) for _, s in AGENT_CHANNEL_SECONDS],
        cfg,
        np.random.default_rng(0),
    )
    np.testing.assert_array_equal(render_raster(scene, FRAME, cfg), plain)


def test_static_road_from_a_moving_ego_lines_up():
    # Ideal sensor, no occlusion: 1 s and 2 s ago the ego was 5 and 10 m behind (10 and 20
    # pixels), so the past views warp by whole pixels and add nothing the current view lacks.
    scene = make_scene(dividers_y=(3.5, -3.5))
    now = render_raster(scene, FRAME, PerceptionConfig.ideal())
    mem = render_raster(scene, FRAME, PerceptionConfig.ideal(memory_seconds=(1.0, 2.0)))
    np.testing.assert_allclose(mem, now, atol=1e-6)


def test_rotated_world_gives_the_same_memory_raster():
    # The same drive in a world rotated by 2 rad and moved far away: the warp uses the poses,
    # not the world axes.
    cfg = PerceptionConfig.ideal(occlusion=True, memory_seconds=(1.0, 2.0))
    agents = [parked(22.0, 2.0, valid=np.arange(61) >= 25)]
    a = render_raster(make_scene(agents=agents), FRAME, cfg)
    b = render_raster(make_scene(agents=agents, heading=2.0, start=(1234.0, -987.0)), FRAME, cfg)
    assert np.abs(a - b).mean() < 1e-3 and np.abs(a - b).max() <= 1.0


def test_memory_recovers_what_an_occluder_hides_now():
    # A car appears at road (22, 2) at frame 25 (0.5 s ago) and hides the divider at y = 3.5
    # behind it now. 2 s ago it was not there: the divider behind it was seen then.
    agents = [parked(22.0, 2.0, valid=np.arange(61) >= 25)]
    scene = make_scene(agents=agents, dividers_y=(3.5,))
    occ = PerceptionConfig.ideal(occlusion=True)
    now = render_raster(scene, FRAME, occ)
    mem = render_raster(scene, FRAME, PerceptionConfig.ideal(occlusion=True, memory_seconds=(2.0,)))
    col = int(np.floor(ego_to_raster(np.array([0.0, 3.5]))[1]))
    r0, r1 = np.round(ego_to_raster(np.array([[20.0, 0.0], [12.0, 0.0]]))[:, 0]).astype(int)  # ego x 12..20 m
    hidden_now = now[Channel.DIVIDER, r0:r1, col : col + 2].max(1)
    seen_then = mem[Channel.DIVIDER, r0:r1, col : col + 2].max(1)
    assert hidden_now.max() == 0.0 and seen_then.min() > 0.5
    # the agent and visibility channels stay those of now
    for ch in (Channel.AGENTS_T0, Channel.AGENTS_T05, Channel.AGENTS_T10, Channel.VISIBILITY):
        np.testing.assert_array_equal(mem[ch], now[ch])


def test_memory_never_adds_what_was_never_seen_or_the_future():
    # A divider hidden now and in every past view stays hidden: a car parked beside it the whole log.
    scene = make_scene(agents=[parked(22.0, 2.0)], dividers_y=(3.5,))
    occ = PerceptionConfig.ideal(occlusion=True)
    now = render_raster(scene, FRAME, occ)
    mem = render_raster(scene, FRAME, PerceptionConfig.ideal(occlusion=True, memory_seconds=(1.0, 2.0)))
    lit_now, lit_mem = now[Channel.DIVIDER] > 0, mem[Channel.DIVIDER] > 0
    col = int(np.floor(ego_to_raster(np.array([0.0, 3.5]))[1]))
    r0, r1 = np.round(ego_to_raster(np.array([[26.0, 0.0], [23.0, 0.0]]))[:, 0]).astype(int)
    assert not lit_mem[r0:r1, col : col + 2].any()  # in every view's shadow
    assert (lit_mem | ~lit_now).all()  # memory only adds
    # Before the log starts there is no memory; past views at frames before 0 are skipped.
    assert len(memory_views(scene, 5, PerceptionConfig(memory_seconds=(1.0, 2.0)))) == 0
    assert len(memory_views(scene, 15, PerceptionConfig(memory_seconds=(1.0, 2.0)))) == 1
    # Only past frames are read: changing the log after FRAME changes nothing.
    later = make_scene(agents=[parked(22.0, 2.0, valid=np.arange(61) <= FRAME)], dividers_y=(3.5,))
    np.testing.assert_array_equal(render_raster(later, FRAME, PerceptionConfig.ideal(occlusion=True, memory_seconds=(1.0, 2.0))), mem)


@pytest.mark.parametrize("bad", [(0.0,), (-1.0,), (1.0, 1.0), ("x",), (float("nan"),)])
def test_bad_memory_seconds(bad):
    with pytest.raises(ConfigError, match="memory_seconds"):
        PerceptionConfig(memory_seconds=bad)


def test_memory_channels_keep_now_and_then_apart():
    # memory_channels: the current channels are exactly the plain raster's; the divider hidden
    # now but seen 2 s ago appears in the divider's memory channel, and nowhere else.
    agents = [parked(22.0, 2.0, valid=np.arange(61) >= 25)]
    scene = make_scene(agents=agents, dividers_y=(3.5,))
    occ = PerceptionConfig.ideal(occlusion=True)
    cfg = PerceptionConfig.ideal(occlusion=True, memory_seconds=(2.0,), memory_channels=True)
    assert cfg.shape == (NUM_CHANNELS + len(MEMORY_CHANNELS),) + occ.shape[1:]
    now = render_raster(scene, FRAME, occ)
    fused = render_raster(scene, FRAME, PerceptionConfig.ideal(occlusion=True, memory_seconds=(2.0,)))
    apart = render_raster(scene, FRAME, cfg)
    assert apart.shape == cfg.shape
    np.testing.assert_array_equal(apart[:NUM_CHANNELS], now)
    # what the fused raster adds to the divider is in the divider's memory channel
    mem_div = apart[MEMORY_CHANNELS[list(MAP_CHANNELS).index(Channel.DIVIDER)]]
    col = int(np.floor(ego_to_raster(np.array([0.0, 3.5]))[1]))
    r0, r1 = np.round(ego_to_raster(np.array([[20.0, 0.0], [12.0, 0.0]]))[:, 0]).astype(int)
    assert now[Channel.DIVIDER, r0:r1, col : col + 2].max() == 0.0 and mem_div[r0:r1, col : col + 2].max(1).min() > 0.5
    np.testing.assert_allclose(np.maximum(now[Channel.DIVIDER], mem_div), fused[Channel.DIVIDER], atol=1e-6)
    # before the log holds a past view the memory channels are empty (and still there)
    early = render_raster(scene, 5, cfg)
    assert early.shape == cfg.shape and not early[NUM_CHANNELS:].any()


def test_memory_channels_need_memory_and_a_bool():
    with pytest.raises(ConfigError, match="memory_channels: needs memory_seconds"):
        PerceptionConfig(memory_channels=True)
    with pytest.raises(ConfigError, match="memory_channels: expected true or false"):
        PerceptionConfig(memory_seconds=(1.0,), memory_channels="yes")
