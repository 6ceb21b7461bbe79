"""The agent velocity head (``agent_velocity``): detection layers and the dense head estimate each
agent's velocity, and the motion modes are offsets from its constant-velocity extrapolation.

Why (docs/findings.md): without it the shipped motion head's top-1 mode scored a final error of
4.5 m on real-train's matched agents, worse than "every agent stands still" (3.7 m), so a lead
vehicle predicted to stop vetoed the ego plan that follows it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from uncad.batch import collate
from uncad.data.samples import build_samples
from uncad.errors import ContractError
from uncad.model.losses import LossConfig, velocity_loss, detection_loss
from uncad.model.motion import AgentHeadConfig, MotionHead
from uncad.model.registry import create_model
from uncad.predictions import AgentPrediction
from uncad.scene import STEP_SECONDS

from test_recipe import RECIPE, _scene


def test_untrained_motion_modes_start_at_constant_velocity():
    """Every mode of an untrained head is centre + v * t to within the small initial offsets."""
    torch.manual_seed(0)
    cfg = AgentHeadConfig(dim=32, heads=2, velocity=True)
    head = MotionHead(cfg)
    b, a = 2, 5
    q = torch.randn(b, a, 32)
    boxes = torch.zeros(b, a, 5)
    boxes[..., 0] = torch.linspace(-10, 10, a)
    vel = torch.zeros(b, a, 2)
    vel[0, 1] = torch.tensor([8.0, 0.0])  # 8 m/s ahead -> 24 m at 3 s
    vel[1, 3] = torch.tensor([0.0, -2.0])
    with torch.no_grad():
        motion, logits, _ = head(q, boxes, torch.randn(b, 4, 32), torch.randn(b, 4, 32), vel)
    t = STEP_SECONDS * torch.arange(1, cfg.steps + 1)
    cv = boxes[:, :, None, None, :2] + vel[:, :, None, None, :] * t[:, None]
    assert motion.shape == (b, a, cfg.motion_modes, cfg.steps, 2)
    assert (motion - cv).abs().max() < 1.0  # the learned offsets start small
    assert motion[0, 1, :, -1, 0].mean() == pytest.approx(-5.0 + 24.0, abs=1.0)
    # The velocity is detached: the motion loss cannot move the detection's estimate.
    vel.requires_grad_(True)
    motion, _, _ = head(q, boxes, torch.randn(b, 4, 32), torch.randn(b, 4, 32), vel)
    assert torch.autograd.grad(motion.sum(), vel, allow_unused=True)[0] is None


def test_motion_head_with_velocity_needs_one():
    head = MotionHead(AgentHeadConfig(dim=32, heads=2, velocity=True))
    with pytest.raises(ContractError, match="velocity"):
        head(torch.randn(1, 3, 32), torch.zeros(1, 3, 5), torch.randn(1, 2, 32), torch.randn(1, 2, 32))


def test_velocity_loss_is_zero_for_the_true_velocity_and_skips_missing_gt():
    gt = torch.tensor([[8.0, 0.0], [0.0, -2.0], [float("nan"), 0.0]])
    assert velocity_loss(gt.nan_to_num(), gt) == 0
    # Huber, beta 1 m/s: linear beyond 1 m/s (8 - 0.5, 2 - 0.5), quadratic inside; the NaN row is left out.
    assert velocity_loss(torch.zeros(3, 2), gt) == pytest.approx((7.5 + 1.5) / 2)
    assert velocity_loss(torch.tensor([[0.5, 0.0]]), torch.zeros(1, 2)) == pytest.approx(0.5 * 0.5**2)
    assert velocity_loss(torch.zeros(0, 2), torch.zeros(0, 2)) == 0


def test_detection_loss_velocity_term_on_a_hand_built_scene():
    """The car of the hand-built scene moves at 8 m/s, the pedestrian stands: a head that reads
    those velocities has det_vel 0; one that says "everything stands" pays for the car."""
    s, _ = build_samples(_scene())
    _, targets = collate(s[3:4])
    gt_boxes, gt_vel = targets.agent_boxes, targets.agent_vel
    logits = torch.full(gt_boxes.shape[:2] + (4,), -5.0)
    logits[0, torch.arange(gt_boxes.shape[1]), targets.agent_cls[0].long()] = 5.0
    roi = ((-30.0, 30.0), (-15.0, 15.0))
    right, _ = detection_loss(gt_boxes, logits, targets, roi, LossConfig(), gt_vel.clone())
    still, _ = detection_loss(gt_boxes, logits, targets, roi, LossConfig(), torch.zeros_like(gt_vel))
    plain, _ = detection_loss(gt_boxes, logits, targets, roi, LossConfig())
    assert "det_vel" not in plain
    assert float(right["det_vel"]) == pytest.approx(0.0, abs=1e-6)
    v = gt_vel[0, targets.agent_mask[0]]
    huber = torch.where(v.abs() < 1.0, 0.5 * v**2, v.abs() - 0.5).sum(-1)
    assert float(still["det_vel"]) == pytest.approx(LossConfig().det_vel * float(huber.mean()), rel=1e-5)
    assert v.abs().sum(-1).max() == pytest.approx(8.0, abs=1e-4)


@pytest.mark.parametrize("family", ["vad", "sparsedrive"])
def test_velocity_planner_trains_and_reports_velocity(family):
    torch.manual_seed(0)
    m = create_model(f"{family}_uncad_tiny", agent_velocity=True, **{**RECIPE, "agent_query_init": "dense"})
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:7])
    out = m(inputs)
    assert out.agents.velocity.shape == out.agents.boxes.shape[:2] + (2,)
    losses = m.loss(out, targets)
    for k in ("det_vel", "det_dense_vel"):
        assert torch.isfinite(losses[k]) and losses[k] > 0
    losses["total"].backward()
    assert m.agent_head.heads[-1].vel.layers[-1].weight.grad.abs().sum() > 0
    assert m.agent_head.dense_vel.weight.grad.abs().sum() > 0


def test_velocity_is_off_by_default_and_old_planners_have_none():
    m = create_model("sparsedrive_base_tiny")
    assert m.config.agent_velocity is False
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:5])
    out = m(inputs)
    assert out.agents.velocity is None
    assert "det_vel" not in m.loss(out, targets)


def test_agent_prediction_checks_the_velocity_shape():
    a = dict(boxes=torch.zeros(1, 3, 5), logits=torch.zeros(1, 3, 4), motion=torch.zeros(1, 3, 2, 6, 2), motion_logits=torch.zeros(1, 3, 2))
    assert AgentPrediction(**a, velocity=torch.zeros(1, 3, 2)).velocity.shape == (1, 3, 2)
    with pytest.raises(ContractError, match="AgentPrediction.velocity"):
        AgentPrediction(**a, velocity=torch.zeros(1, 4, 2))
    p = AgentPrediction(**a, velocity=torch.zeros(1, 3, 2))
    assert dataclasses.replace(p.detach()).velocity is not None
