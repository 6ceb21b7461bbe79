"""Map points snapped onto the sensor's drawn lines (uncad.model.map_snap, ``map_snap_radius``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.batch import collate
from uncad.data.samples import build_samples
from uncad.demo import repo_root
from uncad.errors import ConfigError, ContractError
from uncad.model.families import PlannerConfig
from uncad.model.map_snap import snap_to_raster
from uncad.model.registry import create_model
from uncad.scoring import load_data_for, load_planner, map_quality, predict
from uncad.scene import MapClass
from uncad.sim.perception import MAP_CHANNELS, MEMORY_CHANNELS, Channel, PerceptionConfig

from test_recipe import _scene

CFG = PerceptionConfig()
H, W = CFG.shape[1:]


def _line_raster(channel: int, y: float, channels: int = 8) -> torch.Tensor:
    """A raster [1, C, H, W] with one straight line of ``channel`` along x at lateral offset ``y`` metres."""
    r = torch.zeros(1, channels, H, W)
    col = int(np.floor((CFG.roi_y[1] - y) / CFG.resolution))
    r[0, channel, :, col] = 1.0
    return r


def _element(y: float, n: int = 20) -> torch.Tensor:
    x = torch.linspace(-10.0, 10.0, n)
    return torch.stack([x, torch.full_like(x, y)], -1)  # [P, 2]


def test_points_near_a_drawn_line_move_onto_it_and_nothing_else_moves():
    line_y = 3.0
    col_centre = CFG.roi_y[1] - (np.floor((CFG.roi_y[1] - line_y) / CFG.resolution) + 0.5) * CFG.resolution
    raster = _line_raster(int(Channel.BOUNDARY), line_y)
    pts = torch.stack([_element(3.8), _element(6.0), _element(3.6), _element(3.7)])[None]  # [1, 4, P, 2]
    cls = torch.tensor([[int(MapClass.BOUNDARY), int(MapClass.BOUNDARY), int(MapClass.DIVIDER), int(MapClass.PED_CROSSING)]])
    out = snap_to_raster(pts, cls, raster, radius=2.0)
    assert torch.allclose(out[0, 0, :, 1], torch.full((20,), col_centre))  # 0.8 m off: onto the drawn line
    # along the line the centroid is the centre of the point's own pixel row
    assert (out[0, 0, :, 0] - pts[0, 0, :, 0]).abs().max() <= CFG.resolution / 2 + 1e-6
    assert torch.equal(out[0, 1], pts[0, 1])  # 3 m away: beyond the radius
    assert torch.equal(out[0, 2], pts[0, 2])  # a divider does not read the boundary channel
    assert torch.equal(out[0, 3], pts[0, 3])  # crossings are never snapped
    assert torch.equal(snap_to_raster(pts, cls, raster, radius=0.0), pts)
    far = pts.clone()
    far[0, 0, :, 0] += 100.0  # outside the raster: untouched
    assert torch.equal(snap_to_raster(far, cls, raster, radius=2.0)[0, 0], far[0, 0])


def test_memory_channels_count_as_drawn_each_for_its_own_class():
    div_memory = MEMORY_CHANNELS[MAP_CHANNELS.index(Channel.DIVIDER)]
    bnd_memory = MEMORY_CHANNELS[MAP_CHANNELS.index(Channel.BOUNDARY)]
    raster = _line_raster(div_memory, -2.0, channels=12) + _line_raster(bnd_memory, 6.0, channels=12)
    pts = torch.stack([_element(-2.9), _element(6.8), _element(-2.7)])[None]
    cls = torch.tensor([[int(MapClass.DIVIDER), int(MapClass.BOUNDARY), int(MapClass.BOUNDARY)]])
    out = snap_to_raster(pts, cls, raster, radius=1.5)
    assert (out[0, 0, :, 1] - (-2.0)).abs().max() <= CFG.resolution / 2 + 1e-6  # the divider onto the divider memory
    assert (out[0, 1, :, 1] - 6.0).abs().max() <= CFG.resolution / 2 + 1e-6  # the boundary onto the boundary memory
    assert torch.equal(out[0, 2], pts[0, 2])  # a boundary next to a drawn divider stays


def test_under_mixed_precision_the_sums_stay_in_full_precision():
    raster = _line_raster(int(Channel.BOUNDARY), 13.3)
    pts = _element(12.6)[None, None]
    cls = torch.tensor([[int(MapClass.BOUNDARY)]])
    ref = snap_to_raster(pts, cls, raster, radius=2.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = snap_to_raster(pts, cls, raster, radius=2.0)
    assert low.dtype == pts.dtype and torch.allclose(low, ref, atol=1e-5)


def test_bad_shapes_and_values_are_one_line_errors():
    raster = _line_raster(int(Channel.BOUNDARY), 0.0)
    with pytest.raises(ContractError, match="snap_to_raster: expected points"):
        snap_to_raster(torch.zeros(1, 2, 20), torch.zeros(1, 2, dtype=torch.long), raster, 1.0)
    with pytest.raises(ContractError, match="snap_to_raster.raster"):
        snap_to_raster(torch.zeros(1, 2, 20, 2), torch.zeros(1, 2, dtype=torch.long), raster[..., :10], 1.0)
    with pytest.raises(ConfigError, match="map_snap_radius: expected 0 .off. or metres in .0.5, 4., got 0.2"):
        PlannerConfig(map_snap_radius=0.2)
    with pytest.raises(ConfigError, match="map_snap_radius: reads the raster"):
        PlannerConfig(map_snap_radius=1.0, encoder="camera", camera=object())


def test_the_switch_acts_in_eval_mode_on_the_reported_map_only():
    torch.manual_seed(0)
    m = create_model("vad_uncad_tiny", map_snap_radius=2.0)
    plain = create_model("vad_uncad_tiny")
    plain.load_state_dict(m.state_dict())
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:6])
    m.eval(), plain.eval()
    with torch.no_grad():
        out, ref = m(inputs), plain(inputs)
    assert not torch.equal(out.map.points, ref.map.points)  # some points lie near drawn lines
    assert torch.equal(out.plan.traj, ref.plan.traj)  # the heads read the map they were trained on
    assert torch.equal(out.agents.motion, ref.agents.motion)
    assert torch.equal(out.map.scale, ref.map.scale) and torch.equal(out.map.logits, ref.map.logits)
    m.train(), plain.train()
    assert torch.equal(m(inputs).map.points, plain(inputs).map.points)


def test_snapping_raises_the_shipped_models_map_ap_on_real_training_samples():
    """The choice of the shipped radius, in small: on real-train (never real-val) the shipped
    VAD+UncAD's map mAP and boundary AP rise with 2 m snapping."""
    ckpt = repo_root() / "checkpoints" / "vad_uncad"
    samples = load_data_for([ckpt], "real-train")[::4]  # the raster the checkpoint reads (memory channels)
    res = {r: map_quality(predict(load_planner(ckpt, map_snap_radius=r)[0], samples), samples)["map_ap"] for r in (0.0, 2.0)}
    assert res[2.0]["mean_ap"] > res[0.0]["mean_ap"] + 0.005
    assert res[2.0]["ap_class"]["boundary"] > res[0.0]["ap_class"]["boundary"] + 0.01
