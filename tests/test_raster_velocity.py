"""Agent velocity re-read from the raster's occupancy now and 1.0 s ago (uncad.model.raster_velocity).

Hand-built scenes, rendered by the simulated sensor, give the answer by construction: a car
driving at a known speed, a row of parked cars (a repeated pattern), a detection on empty
space; real val data checks that a noisy estimate gets better, never using GT as input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from test_samples import make_scene, parked
from uncad.errors import ConfigError, ContractError
from uncad.model.raster_velocity import RasterVelocityConfig, refine_velocity
from uncad.sim.perception import PerceptionConfig, render_raster

FRAME = 20  # ego at world x = 10 (5 m/s), yaw 0
IDEAL = PerceptionConfig.ideal()


def _raster(scene, frame=FRAME, cfg=IDEAL):
    return torch.from_numpy(render_raster(scene, frame, cfg))[None]


def _box(x, y, yaw=0.0, length=4.5, width=1.9):
    return torch.tensor([[[x, y, yaw, length, width]]], dtype=torch.float32)


@pytest.mark.parametrize("vx, vy", [(8.0, 0.0), (-6.0, 0.0), (4.0, 1.5)])
def test_a_moving_car_gets_its_speed(vx, vy):
    t = np.arange(61) * 0.1
    car = dict(xy=np.stack([20.0 + vx * t, 2.0 + vy * t], -1), valid=np.ones(61, bool), yaw=np.full(61, np.arctan2(vy, vx)))
    scene = make_scene(agents=[car], dividers_y=())
    ego_x = 5.0 * FRAME * 0.1
    now = car["xy"][FRAME] - [ego_x, 0.0]
    box = _box(*now, yaw=float(np.arctan2(vy, vx)))
    head = torch.tensor([[[vx - 1.5, vy + 1.0]]])  # the head is 1.8 m/s off
    v, matched = refine_velocity(_raster(scene), box, head)
    assert matched.all()
    # past boxes are drawn in the ego frame of now: the world velocity in ego axes (as Targets.agent_vel)
    np.testing.assert_allclose(v[0, 0].numpy(), [vx, vy], atol=0.2)


def test_a_parked_row_stays_parked():
    # Five cars 1.5 m apart: many shifts along the row also land on a car; the template's free
    # space between and beside them picks the right one.
    scene = make_scene(agents=[parked(14.0 + 6.0 * k, -4.0) for k in range(5)], dividers_y=())
    ego_x = 5.0 * FRAME * 0.1
    boxes = torch.tensor([[[14.0 + 6.0 * k - ego_x, -4.0, 0.0, 4.5, 1.9] for k in range(5)]])
    head = torch.full((1, 5, 2), 2.0)  # wrongly moving
    v, matched = refine_velocity(_raster(scene), boxes, head)
    assert matched.all()
    np.testing.assert_allclose(v[0].numpy(), np.zeros((5, 2)), atol=0.2)


def test_a_detection_on_empty_space_keeps_the_head_velocity():
    scene = make_scene(agents=[], dividers_y=())
    head = torch.tensor([[[3.0, -1.0]]])
    v, matched = refine_velocity(_raster(scene), _box(12.0, 3.0), head)
    assert not matched.any()
    torch.testing.assert_close(v, head)


def test_bad_input_names_the_argument():
    r = torch.zeros(1, 8, 120, 60)
    with pytest.raises(ContractError, match="raster"):
        refine_velocity(torch.zeros(1, 8, 10, 10), _box(1, 1), torch.zeros(1, 1, 2))
    with pytest.raises(ContractError, match="velocity"):
        refine_velocity(r, _box(1, 1), torch.zeros(1, 2, 2))
    with pytest.raises(ConfigError, match="search_m"):
        RasterVelocityConfig(search_m=0.0)


def test_real_val_a_noisy_velocity_gets_better():
    from uncad.data.sources import load_data

    samples = load_data("real-val", limit=24)
    n = max(len(s.targets.agent_boxes) for s in samples)
    boxes = torch.zeros(len(samples), n, 5)
    vel = torch.zeros(len(samples), n, 2)
    mask = torch.zeros(len(samples), n, dtype=torch.bool)
    for i, s in enumerate(samples):
        k = len(s.targets.agent_boxes)
        boxes[i, :k], vel[i, :k], mask[i, :k] = torch.as_tensor(s.targets.agent_boxes), torch.as_tensor(s.targets.agent_vel), True
    raster = torch.stack([torch.as_tensor(np.asarray(s.inputs.raster)) for s in samples])
    noisy = vel + 1.5 * torch.randn(vel.shape, generator=torch.Generator().manual_seed(0))
    v, matched = refine_velocity(raster, boxes, noisy)
    use = mask & matched
    assert use.sum() > 100
    before = (noisy - vel).norm(dim=-1)[use].mean()
    after = (v - vel).norm(dim=-1)[use].mean()
    assert after < 0.6 * before, (float(before), float(after))


def test_the_planner_option_moves_only_the_motion_modes():
    # Eval only: the velocity is re-read, the modes (offsets from constant velocity) follow it
    # exactly, and nothing else of the output changes (the plan head reads the agent queries).
    from model_fixtures import tiny_batch
    from uncad.model.registry import create_model
    from uncad.scene import STEP_SECONDS

    torch.manual_seed(0)
    off = create_model("sparsedrive_base_tiny", agent_velocity=True).eval()
    on = create_model("sparsedrive_base_tiny", agent_velocity=True, agent_velocity_from_raster=True).eval()
    on.load_state_dict(off.state_dict())
    inputs, _ = tiny_batch(4)
    with torch.no_grad():
        a, b = off(inputs), on(inputs)
    dv = b.agents.velocity - a.agents.velocity
    t = STEP_SECONDS * torch.arange(1, a.agents.motion.shape[3] + 1)
    assert (dv.abs() > 0.1).any()  # some detections were re-read
    shift = (dv[:, :, None, None, :] * t[:, None]).expand_as(a.agents.motion)
    torch.testing.assert_close(b.agents.motion - a.agents.motion, shift, atol=1e-5, rtol=0)
    torch.testing.assert_close(b.plan.traj, a.plan.traj)
    torch.testing.assert_close(b.agents.boxes, a.agents.boxes)
    on.train()
    with torch.no_grad():
        torch.testing.assert_close(on(inputs).agents.velocity, off.train()(inputs).agents.velocity)  # training: off
    with pytest.raises(ConfigError, match="agent_velocity_from_raster"):
        create_model("sparsedrive_base_tiny", agent_velocity_from_raster=True)
