"""Agent, motion and plan losses on hand-built cases whose value is known by construction."""

import dataclasses

import pytest
import torch

from uncad.predictions import AgentPrediction, MapPrediction, PlanCandidates
from uncad.model.losses import LossConfig, detection_loss, hungarian, motion_loss, plan_loss

from model_fixtures import tiny_batch

ROI = ((-30.0, 30.0), (-15.0, 15.0))
CFG = LossConfig()


def _targets(b=1):
    _, t = tiny_batch(b)
    return t


def _straight(speed=2.0, t=6):
    s = torch.arange(1, t + 1, dtype=torch.float32)
    return torch.stack([speed * s * 0.5, torch.zeros(t)], -1)


def _plan_targets(fut, cmd=2):
    t = _targets(1)
    return dataclasses.replace(t, ego_future=fut[None], ego_future_mask=torch.ones(1, 6, dtype=torch.bool), command=torch.tensor([cmd]))


def _no_map(b=1):
    return MapPrediction(points=torch.zeros(b, 1, 20, 2), logits=torch.full((b, 1, 3), -20.0))


def _no_agents(b=1):
    return AgentPrediction(torch.zeros(b, 1, 5), torch.full((b, 1, 4), -20.0), torch.zeros(b, 1, 1, 6, 2), torch.zeros(b, 1, 1))


def _plan(modes, cmd=2):
    """modes [N, T, 2] for command ``cmd``; the other commands far away."""
    traj = torch.full((1, 3, *modes.shape), 50.0)
    traj[0, cmd] = modes
    return PlanCandidates(traj=traj, logits=torch.zeros(1, 3, modes.shape[0]))


def test_hungarian_finds_the_permutation():
    cost = torch.tensor([[[5.0, 0.0, 9.0], [0.0, 5.0, 9.0], [9.0, 9.0, 0.0], [1.0, 1.0, 1.0]]])
    b, p, g = hungarian(cost, torch.tensor([[True, True, False]]))
    assert b.tolist() == [0, 0] and sorted(zip(g.tolist(), p.tolist())) == [(0, 1), (1, 0)]


def test_detection_exact_boxes_give_zero_box_loss_and_permutation_invariance():
    t = _targets(1)
    gt = t.agent_boxes[0, t.agent_mask[0]]  # [3, 5]
    perm = torch.tensor([2, 0, 1])
    boxes = torch.cat([gt[perm], torch.tensor([[20.0, 10.0, 0.0, 1.0, 1.0]])])[None]  # one extra query
    logits = torch.full((1, 4, 4), -8.0)
    logits[0, torch.arange(3), t.agent_cls[0, perm]] = 8.0
    terms, (bi, pi, gi) = detection_loss(boxes, logits, t, ROI, CFG)
    assert terms["det_box"].item() == pytest.approx(0.0, abs=1e-5)
    assert terms["det_cls"].item() < 1e-3
    assert dict(zip(pi.tolist(), gi.tolist())) == {0: 2, 1: 0, 2: 1}
    # wrong classes cost more than right ones
    bad, _ = detection_loss(boxes, -logits, t, ROI, CFG)
    assert bad["det_cls"] > terms["det_cls"] + 1


def test_detection_without_agents_is_finite_and_trains_the_logits():
    t = _targets(2)
    t = dataclasses.replace(t, agent_mask=torch.zeros_like(t.agent_mask))
    logits = torch.zeros(2, 5, 4, requires_grad=True)
    terms, match = detection_loss(torch.zeros(2, 5, 5), logits, t, ROI, CFG)
    assert match[0].numel() == 0 and terms["det_box"].item() == 0.0
    terms["det_cls"].backward()
    assert (logits.grad > 0).all()  # every score pushed down: there is nothing to detect


def test_motion_winner_by_final_step_and_masking():
    t = _targets(1)
    gt = t.agent_future[0, :3]
    # mode 1 = GT exactly; mode 0 matches the first steps but ends far away
    motion = torch.stack([gt + torch.linspace(0, 5, 6)[None, :, None], gt, gt + 3.0], dim=1)[None]  # [1, 3, K=3, 6, 2]
    agents = AgentPrediction(t.agent_boxes[:, :3], torch.zeros(1, 3, 4), motion, torch.tensor([[[0.0, 2.0, 0.0]] * 3]))
    match = (torch.zeros(3, dtype=torch.long), torch.arange(3), torch.arange(3))
    out = motion_loss(agents, match, t, CFG)
    assert out["motion_reg"].item() == pytest.approx(0.0, abs=1e-6)
    ce = torch.nn.functional.cross_entropy(torch.tensor([0.0, 2.0, 0.0]), torch.tensor(1))
    assert out["motion_cls"].item() == pytest.approx(CFG.motion_cls * ce.item(), rel=1e-5)
    # agent 0 has a mask after step 3 (fixture): garbage after that step must not matter
    motion2 = motion.clone()
    motion2[0, 0, 1, 3:] += 100.0
    out2 = motion_loss(dataclasses.replace(agents, motion=motion2), match, t, CFG)
    assert out2["motion_reg"].item() == pytest.approx(0.0, abs=1e-6)


def test_plan_wta_regression_and_score():
    fut = _straight(2.0)
    modes = torch.stack([_straight(1.0), fut, _straight(3.0)])
    t = _plan_targets(fut)
    out = plan_loss(_plan(modes), _no_map(), _no_agents(), t, CFG)
    assert out["plan_reg"].item() == pytest.approx(0.0, abs=1e-6)
    # scores: all zero logits, target one-hot on mode 1 -> known focal value
    p = 0.5
    pos, neg = -0.25 * (1 - p) ** 2 * torch.log(torch.tensor(p)), -0.75 * p**2 * torch.log(torch.tensor(1 - p))
    assert out["plan_cls"].item() == pytest.approx(CFG.plan_cls * (pos + 2 * neg).item(), rel=1e-5)
    # the winner is chosen for the GT command only: moving another command's modes changes nothing
    shifted = _plan(modes)
    shifted.traj[0, 0] += 7.0
    assert plan_loss(shifted, _no_map(), _no_agents(), t, CFG)["plan_reg"].item() == pytest.approx(0.0, abs=1e-6)
    for k in ("plan_boundary", "plan_collision", "plan_direction"):
        assert out[k].item() == 0.0


def test_plan_ce_scores_rank_the_winner_first():
    """plan_cls_loss="ce": softmax cross-entropy on the winner (mode 1 here): log(3) for equal
    logits, lower when the winner scores highest; a bad value names the key."""
    import math

    fut = _straight(2.0)
    modes = torch.stack([_straight(1.0), fut, _straight(3.0)])
    t = _plan_targets(fut)
    cfg = dataclasses.replace(CFG, plan_cls_loss="ce")
    out = plan_loss(_plan(modes), _no_map(), _no_agents(), t, cfg)
    assert out["plan_cls"].item() == pytest.approx(cfg.plan_cls * math.log(3), rel=1e-5)
    good = _plan(modes)
    good.logits[0, 2, 1] = 3.0
    assert plan_loss(good, _no_map(), _no_agents(), t, cfg)["plan_cls"] < out["plan_cls"] / 4
    with pytest.raises(Exception, match="plan_cls_loss"):
        LossConfig(plan_cls_loss="softmax")


def _line_map(y, cls, score_logit=5.0, along="x"):
    s = torch.linspace(-30, 30, 20)
    pts = torch.stack([s, torch.full_like(s, y)], -1) if along == "x" else torch.stack([torch.full_like(s, y), s], -1)
    logits = torch.full((1, 1, 3), -5.0)
    logits[0, 0, cls] = score_logit
    return MapPrediction(points=pts[None, None], logits=logits)


def test_boundary_constraint_known_value_and_confidence_mask():
    fut = _straight(2.0)
    t = _plan_targets(fut)
    plan = _plan(fut[None])
    # plan points lie on y = 0 at x = 1..6; boundary points on y = 0.5 every 60/19 m: nearest distance
    pts = _line_map(0.5, 2).points[0, 0]
    d = torch.cdist(fut, pts).min(-1).values
    expect = CFG.plan_boundary * torch.relu(CFG.boundary_margin - d).mean()
    out = plan_loss(plan, _line_map(0.5, 2), _no_agents(), t, CFG)
    assert out["plan_boundary"].item() == pytest.approx(expect.item(), rel=1e-4) and expect > 0
    assert plan_loss(plan, _line_map(0.5, 2, score_logit=-5.0), _no_agents(), t, CFG)["plan_boundary"].item() == 0.0
    assert (
        plan_loss(plan, _line_map(0.5, 2), _no_agents(), t, CFG, map_mask=torch.zeros(1, 1, dtype=torch.bool))["plan_boundary"].item()
        == 0.0
    )
    assert plan_loss(plan, _line_map(0.5, 0), _no_agents(), t, CFG)["plan_boundary"].item() == 0.0  # a divider is no boundary


def test_direction_constraint_along_and_across_dividers():
    fut = _straight(2.0)
    t, plan = _plan_targets(fut), _plan(fut[None])
    assert plan_loss(plan, _line_map(0.5, 0), _no_agents(), t, CFG)["plan_direction"].item() == pytest.approx(0.0, abs=1e-6)
    # a divider across the path at x = 3: only steps within direction_distance count, each fully (1 - |cos 90°|)
    across = _line_map(3.0, 0, along="y")
    out = plan_loss(plan, across, _no_agents(), t, CFG)
    near = torch.cdist(fut, across.points[0, 0]).min(-1).values <= CFG.direction_distance
    assert 0 < near.sum() < 6  # some steps are near the divider, some are not
    assert out["plan_direction"].item() == pytest.approx(CFG.plan_direction * near.float().mean().item(), rel=1e-5)


def test_collision_constraint_known_value_and_score_mask():
    fut = _straight(2.0)
    t, plan = _plan_targets(fut), _plan(fut[None])
    motion = (fut + torch.tensor([1.0, 0.5]))[None, None, None]  # one agent, one mode, always 1 m ahead and 0.5 m left
    agents = AgentPrediction(torch.zeros(1, 1, 5), torch.full((1, 1, 4), 5.0), motion, torch.zeros(1, 1, 1))
    out = plan_loss(plan, _no_map(), agents, t, CFG)
    expect = CFG.plan_collision * ((CFG.collision_lon - 1.0) + (CFG.collision_lat - 0.5))
    assert out["plan_collision"].item() == pytest.approx(expect, rel=1e-5)
    quiet = dataclasses.replace(agents, logits=torch.full((1, 1, 4), -5.0))
    assert plan_loss(plan, _no_map(), quiet, t, CFG)["plan_collision"].item() == 0.0
    far = dataclasses.replace(agents, motion=motion + torch.tensor([0.0, 2.0]))
    assert plan_loss(plan, _no_map(), far, t, CFG)["plan_collision"].item() == 0.0
