"""UCAS selection: the 300 reference cases, hand-built scenes and a per-frame loop oracle."""

from __future__ import annotations

import gzip
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from uncad.errors import ConfigError, ContractError
from uncad.geometry import lidar_to_ego, lidar_yaw_to_ego
from uncad.predictions import AgentPrediction, MapPrediction, PlanCandidates
from uncad.scene import AgentClass, MapClass
from uncad.select import UCASConfig, select_plan, select_trajectory

DATA = Path(__file__).parent / "data" / "ucas_reference.json.gz"
NEG = -1e4  # logit of a class that is absent


# --------------------------------------------------------------------------------------------
# Reference vectors (lidar frame, x right / y forward) -> uncad inputs (ego frame)


@pytest.fixture(scope="module")
def cases():
    with gzip.open(DATA, "rt") as f:
        return json.load(f)["cases"]


def _logit(p):
    p = np.asarray(p, dtype=np.float64)
    return np.log(p / (1 - p))


def reference_batch(cases, dtype=torch.float32):
    """All cases as one padded batch in the ego frame, with masks."""
    B = len(cases)
    M = max(1, max(len(c["inputs"]["map"]) for c in cases))
    A = max(1, max(len(c["inputs"]["agents"]) for c in cases))
    traj = np.zeros((B, 6, 6, 2))
    logits = np.zeros((B, 6))
    pts = np.zeros((B, M, 20, 2))
    scale = np.ones((B, M, 20, 2))
    map_logits = np.full((B, M, 3), NEG)
    map_mask = np.zeros((B, M), bool)
    boxes = np.zeros((B, A, 5))
    boxes[..., 3:] = 1.0
    agent_logits = np.full((B, A, 4), NEG)
    motion = np.zeros((B, A, 1, 6, 2))
    agent_mask = np.zeros((B, A), bool)
    for i, c in enumerate(cases):
        inp = c["inputs"]
        traj[i] = lidar_to_ego(np.array(inp["ego"]["traj"]))
        logits[i] = inp["ego"]["logits"]
        for m, el in enumerate(inp["map"]):
            pts[i, m] = lidar_to_ego(np.array(el["pts"]))
            # b is per lidar axis; ego x is lidar y and ego y is lidar -x, so the scales swap.
            scale[i, m] = np.array(el["b"])[:, ::-1]
            map_logits[i, m, int(MapClass[el["label"].upper()])] = _logit(el["score"])
            map_mask[i, m] = True
        for a, ag in enumerate(inp["agents"]):
            x, y, length, width, yaw = ag["box"]
            boxes[i, a, :2] = lidar_to_ego(np.array([x, y]))
            boxes[i, a, 2] = lidar_yaw_to_ego(yaw)
            boxes[i, a, 3:] = (length, width)
            cls = AgentClass[ag["cls"].upper()] if ag["cls"].upper() in AgentClass.__members__ else AgentClass.OTHER
            agent_logits[i, a, int(cls)] = _logit(ag["score"])
            motion[i, a, 0] = lidar_to_ego(np.array(ag["traj"]))
            agent_mask[i, a] = True
    t = lambda x: torch.tensor(x, dtype=dtype)  # noqa: E731
    map_pred = MapPrediction(points=t(pts), logits=t(map_logits), scale=t(scale))
    agents = AgentPrediction(boxes=t(boxes), logits=t(agent_logits), motion=t(motion), motion_logits=torch.zeros(B, A, 1, dtype=dtype))
    return t(traj), t(logits), map_pred, agents, torch.tensor(map_mask), torch.tensor(agent_mask)


@pytest.mark.parametrize("setting", ["vad", "sd"])
def test_reference_cases_every_term(cases, setting):
    config = UCASConfig.vad() if setting == "vad" else UCASConfig.sparsedrive()
    traj, logits, map_pred, agents, map_mask, agent_mask = reference_batch(cases)
    sel = select_trajectory(traj, logits, map_pred, agents, config, map_mask=map_mask, agent_mask=agent_mask)
    exp = [c[f"{setting}_fixed"] for c in cases]
    col = lambda k: np.array([e[k] for e in exp])  # noqa: E731

    # Map-side terms do not depend on the two corrected defects: exact for every case.
    np.testing.assert_array_equal(sel.unc_flag.numpy(), col("unc_flag").astype(bool))
    np.testing.assert_array_equal(sel.bd_dist_steps.sum(-1).numpy(), col("bd_dist_steps"))
    np.testing.assert_array_equal(sel.bd_cross_steps.sum(-1).numpy(), col("bd_cross_steps"))
    np.testing.assert_array_equal(sel.bd_steps.sum(-1).numpy(), col("bd_steps"))
    np.testing.assert_array_equal((sel.bd_cross_steps & ~sel.bd_dist_steps).sum(-1).numpy(), col("bd_cross_only_steps"))
    ref_nll = col("min_nll").astype(np.float64)
    none = ref_nll >= 1e6
    np.testing.assert_array_equal(np.isinf(sel.min_nll.numpy()), none)
    np.testing.assert_allclose(sel.min_nll.numpy()[~none], ref_nll[~none], rtol=1e-4, atol=1e-3)
    has_bd = np.isfinite(sel.bd_min_dist.numpy())
    np.testing.assert_allclose(sel.bd_min_dist.numpy()[has_bd], col("bd_min_dist")[has_bd], atol=2e-4)
    if setting == "vad":
        np.testing.assert_array_equal(sel.unc_flag_raw.numpy(), col("unc_flag_raw").astype(bool))
        np.testing.assert_array_equal(sel.unc_cleared.numpy(), col("unc_all_cleared"))

    # Agent-side terms and the selection: exact where the entry is stable; a case on a
    # threshold edge (stable = false) may differ by one collision pair per candidate.
    stable = col("stable").astype(bool)
    assert stable.sum() >= 297
    hits = sel.agent_hits.numpy()
    np.testing.assert_array_equal(hits[stable], col("agent_hits")[stable])
    assert np.abs(hits[~stable] - col("agent_hits")[~stable]).max(initial=0) <= 1
    np.testing.assert_array_equal(sel.num_col.numpy()[stable], col("num_col")[stable])
    np.testing.assert_array_equal(sel.kept.numpy()[stable], col("kept").astype(bool)[stable])
    np.testing.assert_array_equal(sel.index.numpy()[stable], col("selected")[stable])
    sel_traj = np.stack([lidar_to_ego(np.array(e["final_traj"])) for e in exp])
    np.testing.assert_allclose(sel.traj.numpy()[stable], sel_traj[stable], atol=1e-4)


def test_reference_cases_differ_from_unfixed_code_as_documented(cases):
    """The fixed entries differ from the reference's own selection in 51 (VAD) / 26 (SD) cases."""
    traj, logits, map_pred, agents, map_mask, agent_mask = reference_batch(cases)
    for setting, config, n_diff in (("vad", UCASConfig.vad(), 51), ("sd", UCASConfig.sparsedrive(), 26)):
        sel = select_trajectory(traj, logits, map_pred, agents, config, map_mask=map_mask, agent_mask=agent_mask)
        ref = np.array([c["ref"][f"{setting}_selected"] for c in cases])
        stable = np.array([c[f"{setting}_fixed"]["stable"] for c in cases])
        fixed = np.array([c[f"{setting}_fixed"]["selected"] for c in cases])
        assert (fixed != ref).sum() == n_diff
        assert ((sel.index.numpy() != ref) & stable).sum() == ((fixed != ref) & stable).sum()


def test_reference_cases_padding_does_not_matter(cases):
    """Each case alone (no padding) gives the same terms as inside the padded 300-case batch."""
    traj, logits, map_pred, agents, map_mask, agent_mask = reference_batch(cases)
    full = select_trajectory(traj, logits, map_pred, agents, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    for i in (0, 7, 42, 123, 299):
        one = reference_batch([cases[i]])
        alone = select_trajectory(one[0], one[1], one[2], one[3], UCASConfig.vad(), map_mask=one[4], agent_mask=one[5])
        assert int(alone.index) == int(full.index[i])
        assert torch.equal(alone.num_col[0], full.num_col[i])
        assert torch.equal(alone.agent_hit_steps[0], full.agent_hit_steps[i])


# --------------------------------------------------------------------------------------------
# Hand-built scenes (ego frame). Helpers build one sample; every answer follows by construction.


def straight(n=6, speed=2.0, lateral=0.0):
    """n candidates driving along +x at ``speed`` m per step, offset by ``lateral`` m each."""
    t = torch.arange(1, 7, dtype=torch.float64) * speed
    return torch.stack([torch.stack([t, torch.full_like(t, lateral * k)], -1) for k in range(n)])


def map_of(elements, p_boundary=0.9, scale=None):
    """MapPrediction of one sample; ``elements`` are [P, 2] polylines of class boundary."""
    pts = torch.stack([torch.as_tensor(e, dtype=torch.float64) for e in elements])[None]
    logits = torch.full(pts.shape[:2] + (3,), NEG, dtype=torch.float64)
    logits[..., int(MapClass.BOUNDARY)] = math.log(p_boundary / (1 - p_boundary))
    sc = torch.full_like(pts, 5.0) if scale is None else torch.as_tensor(scale, dtype=torch.float64).expand_as(pts).clone()
    return MapPrediction(points=pts, logits=logits, scale=sc)


def line(x0, y0, x1, y1, n=20):
    s = torch.linspace(0, 1, n, dtype=torch.float64)[:, None]
    return torch.tensor([x0, y0], dtype=torch.float64) * (1 - s) + torch.tensor([x1, y1], dtype=torch.float64) * s


def agents_of(boxes, futures, score=0.9):
    """AgentPrediction of one sample: boxes [A, 5], futures [A, T, 2], one mode each."""
    boxes = torch.as_tensor(boxes, dtype=torch.float64)[None]
    motion = torch.as_tensor(futures, dtype=torch.float64)[None, :, None]
    logits = torch.full(boxes.shape[:2] + (4,), NEG, dtype=torch.float64)
    logits[..., 0] = math.log(score / (1 - score))
    return AgentPrediction(
        boxes=boxes, logits=logits, motion=motion, motion_logits=torch.zeros(boxes.shape[:2] + (1,), dtype=torch.float64)
    )


AGENTS_ONLY = UCASConfig.vad(use_uncertainty=False, use_boundary=False)


def test_confident_boundary_crossing_is_rejected():
    # Candidate 0 drives straight; 1 drifts left 1.25 m per step through a boundary wall at
    # y = 3 m between its 2nd and 3rd waypoints, far from the wall's two points (x = +-30 m).
    traj = torch.stack([straight(1)[0], torch.stack([torch.arange(1, 7.0) * 2, torch.arange(1, 7.0) * 1.25], -1).double()])
    wall = torch.tensor([[-30.0, 3.0], [30.0, 3.0]], dtype=torch.float64)  # two points, 60 m apart
    mp = map_of([wall])
    logits = torch.tensor([[0.0, 5.0]], dtype=torch.float64)  # the scorer prefers the swerve
    sel = select_trajectory(traj[None], logits, mp, None, UCASConfig.vad(use_uncertainty=False))
    assert sel.bd_cross_steps[0, 1].tolist() == [False, False, True, False, False, False]
    assert not sel.bd_dist_steps.any() and not sel.bd_steps[0, 0].any()
    assert sel.kept[0].tolist() == [True, False] and int(sel.index) == 0
    assert sel.rescored_logits[0, 1] == 5.0 - 999.0
    # An unconfident wall (p = 0.3 < 0.4) is ignored and the scorer's choice stands.
    sel = select_trajectory(traj[None], logits, map_of([wall], p_boundary=0.3), None, UCASConfig.vad(use_uncertainty=False))
    assert not sel.bd_steps.any() and int(sel.index) == 1


def test_crossing_ignores_parallel_and_zero_length_segments():
    traj = straight(1)[None]  # segments along y = 0 from the origin to (12, 0)
    zero = torch.zeros(1, 1, dtype=torch.float64)
    cfg = UCASConfig.vad(use_uncertainty=False, boundary_distance=0.0)  # crossing only
    collinear = map_of([torch.tensor([[3.0, 0.0], [7.0, 0.0]], dtype=torch.float64)])  # overlaps, parallel
    assert not select_trajectory(traj, zero, collinear, None, cfg).bd_cross_steps.any()
    dot = map_of([torch.tensor([[3.0, 0.0], [3.0, 0.0]], dtype=torch.float64)])  # zero length, on the path
    assert not select_trajectory(traj, zero, dot, None, cfg).bd_cross_steps.any()
    across = map_of([torch.tensor([[3.0, -1.0], [3.0, 1.0]], dtype=torch.float64)])
    assert select_trajectory(traj, zero, across, None, cfg).bd_cross_steps[0, 0].tolist() == [False, True, False, False, False, False]
    # Only the element nearest each waypoint is tested: a far crossing wall is shadowed at the
    # steps where another (non-crossing) boundary is nearer.
    near_wall = torch.tensor([[4.2, 0.5], [4.2, 0.6]], dtype=torch.float64)  # nearest to waypoint (4, 0)
    wall = torch.tensor([[3.0, -1.0], [3.0, 1.0]], dtype=torch.float64)
    sel = select_trajectory(traj, zero, map_of([wall, near_wall]), None, cfg)
    assert not sel.bd_cross_steps.any()


def test_boundary_distance_threshold_is_inclusive_per_step():
    traj = straight(1)[None]  # waypoints (2, 0), (4, 0), ... (12, 0)
    # Boundary points 1.65 m to the left of the 2nd and 5th waypoints only (a 2-point element).
    for gap, hits in ((1.65, 2), (1.66, 0)):
        mp = map_of([torch.tensor([[4.0, gap], [10.0, gap]], dtype=torch.float64)])
        sel = select_trajectory(traj, torch.zeros(1, 1, dtype=torch.float64), mp, None, UCASConfig.vad(use_uncertainty=False))
        assert int(sel.bd_dist_steps.sum()) == hits
    assert sel.bd_dist_steps.sum() == 0 and sel.bd_min_dist[0, 0] == pytest.approx(1.66)
    # SparseDrive's 1.4 m threshold does not reach 1.65 m.
    mp = map_of([torch.tensor([[4.0, 1.65], [10.0, 1.65]], dtype=torch.float64)])
    sel = select_trajectory(traj, torch.zeros(1, 1, dtype=torch.float64), mp, None, UCASConfig.sparsedrive(use_uncertainty=False))
    assert not sel.bd_dist_steps.any()


def test_tight_ellipse_flags_and_wide_ellipse_cannot():
    traj = straight(2, lateral=-6.0)[None]  # candidate 0 on y = 0, candidate 1 on y = -6
    pts = line(0.0, 0.3, 20.0, 0.3)  # boundary points 0.3 m beside candidate 0
    # Tight: b = (0.5, 0.5) -> inside ellipse, NLL = 2 ln(1) + |dx|/0.5 + 0.3/0.5 < 2.5.
    sel = select_trajectory(
        traj, torch.zeros(1, 2, dtype=torch.float64), map_of([pts], scale=[0.5, 0.5]), None, UCASConfig.vad(use_boundary=False)
    )
    assert sel.unc_flag[0].tolist() == [True, False]
    assert sel.min_nll[0, 0] < 2.5 and math.isinf(sel.min_nll[0, 1])
    assert sel.kept[0].tolist() == [False, True] and int(sel.index) == 1
    # Wide: b_x * b_y = 2 * 1.6 = 3.2 m^2 >= e^2.5 / 4: the waypoints are inside, NLL >= 2.5.
    sel = select_trajectory(
        traj, torch.zeros(1, 2, dtype=torch.float64), map_of([pts], scale=[2.0, 1.6]), None, UCASConfig.vad(use_boundary=False)
    )
    assert torch.isfinite(sel.min_nll[0, 0]) and sel.min_nll[0, 0] >= math.log(4 * 3.2)
    assert not sel.unc_flag.any()


def test_ellipse_axes_follow_the_frame():
    """b_x scales the x offset: the same point is inside for b = (2, 0.1) and outside for (0.1, 2)."""
    traj = torch.tensor([[[[2.0, 0.0]] * 6]], dtype=torch.float64)  # static candidate at (2, 0)
    pts = torch.tensor([[3.0, 0.0], [3.0, 0.0]], dtype=torch.float64)  # 1 m ahead of it
    inside = select_trajectory(
        traj, torch.zeros(1, 1, dtype=torch.float64), map_of([pts], scale=[2.0, 0.1]), None, UCASConfig.vad(use_boundary=False)
    )
    outside = select_trajectory(
        traj, torch.zeros(1, 1, dtype=torch.float64), map_of([pts], scale=[0.1, 2.0]), None, UCASConfig.vad(use_boundary=False)
    )
    assert float(inside.min_nll) == pytest.approx(math.log(4.0) + math.log(0.2) + 0.5)
    assert math.isinf(float(outside.min_nll))


def test_all_flagged_clearing_rules():
    traj = straight(3, lateral=0.1)[None]
    mp = map_of([line(0.0, 0.2, 14.0, 0.2)], scale=[0.5, 0.5])  # every candidate inside
    far_agent = agents_of([[0.0, 40.0, 0.0, 4.0, 2.0]], [[[0.0, 40.0]] * 6])
    logits = torch.tensor([[0.0, 2.0, 1.0]], dtype=torch.float64)
    cfg = UCASConfig.vad(use_boundary=False)
    with_agent = select_trajectory(traj, logits, mp, far_agent, cfg)
    assert with_agent.unc_flag_raw.all() and not with_agent.unc_flag.any() and bool(with_agent.unc_cleared)
    no_agent = select_trajectory(traj, logits, mp, None, cfg)  # VAD's map-only path keeps flags
    assert no_agent.unc_flag.all() and not bool(no_agent.unc_cleared)
    weak_agent = agents_of([[0.0, 40.0, 0.0, 4.0, 2.0]], [[[0.0, 40.0]] * 6], score=0.3)  # filtered: map-only path
    assert select_trajectory(traj, logits, mp, weak_agent, cfg).unc_flag.all()
    assert select_trajectory(traj, logits, mp, None, replace(cfg, clear_all_flagged="always")).unc_cleared.all()
    sd = select_trajectory(traj, logits, mp, far_agent, UCASConfig.sparsedrive(use_boundary=False))
    assert sd.unc_flag.all()
    # All flagged or all cleared, every count ties and the scorer's choice (index 1) stands.
    for s in (with_agent, no_agent, sd):
        assert s.kept.all() and int(s.index) == 1


def test_agent_hits_counted_per_step():
    # Ego drives +x at 2 m/step; its box (centre 0.4 m ahead, half length 4.084 * 1.05 / 2 =
    # 2.144 m, half width 0.97 m) and a parked 4 x 2 m agent at (6, 0), i.e. x in [4, 8], lie on
    # the same line, so they collide exactly when their x intervals overlap: waypoints 2..8.
    traj = straight(1)[None]
    parked = agents_of([[6.0, 0.0, 0.0, 4.0, 2.0]], [[[6.0, 0.0]] * 6])
    sel = select_trajectory(traj, torch.zeros(1, 1, dtype=torch.float64), None, parked, AGENTS_ONLY)
    front = 2.0 * torch.arange(1, 7) + 0.4 + 4.084 * 1.05 / 2
    rear = 2.0 * torch.arange(1, 7) + 0.4 - 4.084 * 1.05 / 2
    expected = ((front >= 4.0) & (rear <= 8.0)).long()
    assert expected.tolist() == [1, 1, 1, 1, 0, 0]
    assert sel.agent_hit_steps[0, 0].tolist() == expected.tolist() and int(sel.agent_hits) == 4
    # Two copies of the agent count twice; a low-score copy (0.4, VAD needs > 0.4) does not.
    two = agents_of([[6.0, 0.0, 0.0, 4.0, 2.0]] * 2, [[[6.0, 0.0]] * 6] * 2)
    assert int(select_trajectory(traj, torch.zeros(1, 1, dtype=torch.float64), None, two, AGENTS_ONLY).agent_hits) == 8
    weak = agents_of([[6.0, 0.0, 0.0, 4.0, 2.0]], [[[6.0, 0.0]] * 6], score=0.4)
    assert int(select_trajectory(traj, torch.zeros(1, 1, dtype=torch.float64), None, weak, AGENTS_ONLY).agent_hits) == 0
    inclusive = replace(AGENTS_ONLY, agent_score_inclusive=True)  # SparseDrive's comparison
    assert int(select_trajectory(traj, torch.zeros(1, 1, dtype=torch.float64), None, weak, inclusive).agent_hits) == 4


def test_forward_offset_and_heading():
    # A static candidate at the origin keeps heading +x; its box (half length 4.084 * 1.05 / 2
    # = 2.144 m) is centred 0.4 m ahead: x in [-1.744, 2.544] instead of [-2.144, 2.144].
    static = torch.zeros(1, 1, 6, 2, dtype=torch.float64)
    zero = torch.zeros(1, 1, dtype=torch.float64)
    no_offset = replace(AGENTS_ONLY, ego_forward_offset=0.0)
    ahead = agents_of([[2.4, 0.0, 0.0, 0.2, 0.2]], [[[2.4, 0.0]] * 6])  # x in [2.3, 2.5]
    behind = agents_of([[-2.0, 0.0, 0.0, 0.2, 0.2]], [[[-2.0, 0.0]] * 6])  # x in [-2.1, -1.9]
    assert select_trajectory(static, zero, None, ahead, AGENTS_ONLY).agent_hits.item() == 6
    assert select_trajectory(static, zero, None, ahead, no_offset).agent_hits.item() == 0
    assert select_trajectory(static, zero, None, behind, AGENTS_ONLY).agent_hits.item() == 0
    assert select_trajectory(static, zero, None, behind, no_offset).agent_hits.item() == 6
    # Driving +y, the box turns with the trajectory: 1.94 m wide across x, 4.29 m long along y,
    # centred 0.4 m ahead of each waypoint (0, 2k). A small agent 1.5 m to the side never
    # touches it (it would if the box kept facing +x); one 0.8 m to the side at y = 6.4 touches
    # the boxes of waypoints 4, 6 and 8 (centres within 2.144 + 0.1 m of 6.4).
    up = torch.stack([torch.zeros(6), torch.arange(1, 7) * 2.0], -1).double()[None, None]
    side = agents_of([[1.5, 6.4, 0.0, 0.2, 0.2]], [[[1.5, 6.4]] * 6])
    assert select_trajectory(up, zero, None, side, AGENTS_ONLY).agent_hits.item() == 0
    near = agents_of([[0.8, 6.4, 0.0, 0.2, 0.2]], [[[0.8, 6.4]] * 6])
    assert select_trajectory(up, zero, None, near, AGENTS_ONLY).agent_hit_steps[0, 0].tolist() == [0, 1, 1, 1, 0, 0]


def test_all_tie_keeps_scorer_choice_and_equal_logits_take_lowest_index():
    traj = straight(4, lateral=0.5)[None]
    logits = torch.tensor([[0.1, 0.7, 0.3, 0.2]], dtype=torch.float64)
    sel = select_trajectory(traj, logits, None, None, AGENTS_ONLY)
    assert sel.kept.all() and int(sel.index) == int(logits.argmax()) == 1
    assert torch.equal(sel.rescored_logits, logits)
    sel = select_trajectory(traj, torch.tensor([[0.1, 0.7, 0.7, 0.2]], dtype=torch.float64), None, None, AGENTS_ONLY)
    assert int(sel.index) == 1


def test_selection_is_within_kept_even_for_huge_logit_spread():
    traj = straight(2, lateral=-6.0)[None]
    pts = line(0.0, 0.3, 20.0, 0.3)
    logits = torch.tensor([[5000.0, 0.0]], dtype=torch.float64)  # 5000 - 999 would still win
    sel = select_trajectory(traj, logits, map_of([pts], scale=[0.5, 0.5]), None, UCASConfig.vad(use_boundary=False))
    assert sel.kept[0].tolist() == [False, True] and int(sel.index) == 1


def test_inputs_unchanged_and_deterministic(cases):
    traj, logits, map_pred, agents, map_mask, agent_mask = reference_batch(cases[:40])
    snapshot = [
        t.clone() for t in (traj, logits, map_pred.points, map_pred.scale, map_pred.logits, agents.boxes, agents.logits, agents.motion)
    ]
    a = select_trajectory(traj, logits, map_pred, agents, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    b = select_trajectory(traj, logits, map_pred, agents, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    after = (traj, logits, map_pred.points, map_pred.scale, map_pred.logits, agents.boxes, agents.logits, agents.motion)
    assert all(torch.equal(x, y) for x, y in zip(snapshot, after))
    for name in a.__dataclass_fields__:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_select_plan_uses_the_command(cases):
    traj, logits, map_pred, agents, map_mask, agent_mask = reference_batch(cases[:8])
    B = traj.shape[0]
    plan = PlanCandidates(traj=torch.stack([traj + 50.0, traj, traj - 50.0], 1), logits=torch.stack([logits, logits, logits], 1))
    command = torch.full((B,), 1)
    via_plan = select_plan(plan, command, map_pred, agents, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    direct = select_trajectory(traj, logits, map_pred, agents, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    assert torch.equal(via_plan.index, direct.index) and torch.equal(via_plan.num_col, direct.num_col)


def test_bad_inputs_raise_one_line_errors():
    traj = straight(2)[None]
    with pytest.raises(ContractError, match=r"logits: expected shape \[1, 2\]"):
        select_trajectory(traj, torch.zeros(1, 3), None, None, AGENTS_ONLY)
    with pytest.raises(ContractError, match="traj: expected finite"):
        select_trajectory(traj * float("nan"), torch.zeros(1, 2), None, None, AGENTS_ONLY)
    with pytest.raises(ContractError, match="map_pred: expected a MapPrediction"):
        select_trajectory(traj, torch.zeros(1, 2), None, None, UCASConfig.vad())
    mp = map_of([line(0, 1, 5, 1)])
    with pytest.raises(ContractError, match="scale: expected Laplace scales"):
        select_trajectory(traj, torch.zeros(1, 2), MapPrediction(mp.points, mp.logits), None, UCASConfig.vad())
    with pytest.raises(ConfigError, match="clear_all_flagged"):
        UCASConfig(clear_all_flagged="sometimes")
    short = agents_of([[5.0, 0.0, 0.0, 4.0, 2.0]], [[[5.0, 0.0]] * 3])
    with pytest.raises(ContractError, match="at least 6 future steps"):
        select_trajectory(traj, torch.zeros(1, 2), None, short, AGENTS_ONLY)


# --------------------------------------------------------------------------------------------
# Oracle: the algorithm read plainly, one frame, one candidate, one step at a time.


def oracle(traj, logits, pts, scale, map_logits, map_mask, boxes, agent_logits, motion, motion_logits, agent_mask, cfg):
    """Per-frame UCAS in plain Python. Returns (index, num_col, unc, min_nll, bd, agent_steps)."""
    N, T, _ = traj.shape
    sig = lambda z: 1 / (1 + math.exp(-z))  # noqa: E731
    kept_el = []
    for m in range(len(pts)):
        s = map_logits[m][2] if cfg.boundary_score_is_logit else sig(map_logits[m][2])
        top_ok = (not cfg.boundary_top_class_only) or int(np.argmax(map_logits[m])) == 2
        if map_mask[m] and s >= cfg.boundary_score_min and top_ok:
            kept_el.append(m)

    def heading(track, start):
        if math.dist(track[-1], track[0]) < cfg.static_displacement:
            return [start] * (len(track) - 1)
        out = []
        for t in range(1, len(track)):
            a, b = (track[t - 1], track[t + 1]) if t + 1 < len(track) else (track[t - 1], track[t])
            d = (b[0] - a[0], b[1] - a[1])
            out.append(start if d == (0.0, 0.0) else math.atan2(d[1], d[0]))
        return out

    def corners(cx, cy, yaw, length, width):
        c, s = math.cos(yaw), math.sin(yaw)
        return [
            (cx + c * u - s * v, cy + s * u + c * v)
            for u, v in ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2))
        ]

    def inside(pt, cx, cy, yaw, length, width):
        dx, dy = pt[0] - cx, pt[1] - cy
        u = math.cos(yaw) * dx + math.sin(yaw) * dy
        v = -math.sin(yaw) * dx + math.cos(yaw) * dy
        return -length / 2 <= u <= length / 2 and -width / 2 <= v <= width / 2

    def crosses(a0, a1, b0, b1):
        dx1, dy1, dx2, dy2 = a1[0] - a0[0], a1[1] - a0[1], b1[0] - b0[0], b1[1] - b0[1]
        det = dx1 * dy2 - dx2 * dy1
        if det == 0:
            return False
        t1 = ((b0[0] - a0[0]) * dy2 - (b0[1] - a0[1]) * dx2) / det
        t2 = ((b0[0] - a0[0]) * dy1 - (b0[1] - a0[1]) * dx1) / det
        return 0 <= t1 <= 1 and 0 <= t2 <= 1

    valid_agents = []
    for a in range(len(boxes)):
        score = max(sig(z) for z in agent_logits[a])
        ok = score >= cfg.agent_score_min if cfg.agent_score_inclusive else score > cfg.agent_score_min
        if agent_mask[a] and ok:
            k = int(np.argmax(motion_logits[a]))
            track = [tuple(boxes[a][:2])] + [tuple(p) for p in motion[a][k][:T]]
            valid_agents.append((track[1:], heading(track, boxes[a][2]), boxes[a][3], boxes[a][4]))

    min_nll, unc, bd, agent_steps = [], [], [], []
    for n in range(N):
        best = math.inf
        steps_bd, steps_ag = [], []
        track = [(0.0, 0.0)] + [tuple(p) for p in traj[n]]
        yaws = heading(track, 0.0)
        for t in range(T):
            p = track[t + 1]
            if cfg.use_uncertainty:
                for m in kept_el:
                    for q, (bx, by) in zip(pts[m], scale[m]):
                        dx, dy = p[0] - q[0], p[1] - q[1]
                        if (dx / bx) ** 2 + (dy / by) ** 2 <= 1:
                            best = min(best, math.log(2 * bx) + abs(dx) / bx + math.log(2 * by) + abs(dy) / by)
            hit = False
            if cfg.use_boundary and kept_el:
                dists = [min(math.dist(p, q) for q in pts[m]) for m in kept_el]
                nearest = kept_el[int(np.argmin(dists))]
                hit = min(dists) <= cfg.boundary_distance or any(
                    crosses(track[t], p, pts[nearest][j], pts[nearest][j + 1]) for j in range(len(pts[nearest]) - 1)
                )
            steps_bd.append(hit)
            count = 0
            if cfg.use_agents:
                L, W = cfg.ego_length * cfg.ego_scale, cfg.ego_width * cfg.ego_scale
                ex = p[0] + cfg.ego_forward_offset * math.cos(yaws[t])
                ey = p[1] + cfg.ego_forward_offset * math.sin(yaws[t])

                def touch(ax, ay, ayaw, al, aw, cx, cy, cyaw, length, width):
                    return any(inside(c, cx, cy, cyaw, length, width) for c in corners(ax, ay, ayaw, al, aw)) or any(
                        inside(c, ax, ay, ayaw, al, aw) for c in corners(cx, cy, cyaw, length, width)
                    )

                for a_track, a_yaws, al, aw in valid_agents:
                    ax, ay = a_track[t]
                    hit = touch(ax, ay, a_yaws[t], al, aw, ex, ey, yaws[t], L, W)
                    if cfg.added_contact_only:
                        # The ego standing at the origin (heading 0) for the whole horizon.
                        s_margin = touch(ax, ay, a_yaws[t], al, aw, cfg.ego_forward_offset, 0.0, 0.0, L, W)
                        s_foot = touch(ax, ay, a_yaws[t], al, aw, cfg.ego_forward_offset, 0.0, 0.0, cfg.ego_length, cfg.ego_width)
                        if s_foot:
                            hit = False
                        elif s_margin:
                            hit = touch(ax, ay, a_yaws[t], al, aw, ex, ey, yaws[t], cfg.ego_length, cfg.ego_width)
                    count += int(hit)
            steps_ag.append(count)
        min_nll.append(best)
        unc.append(best < cfg.nll_threshold)
        bd.append(steps_bd)
        agent_steps.append(steps_ag)
    if all(unc) and (cfg.clear_all_flagged == "always" or (cfg.clear_all_flagged == "if_agents" and valid_agents)):
        unc = [False] * N
    num_col = [sum(agent_steps[n]) + int(unc[n]) + sum(bd[n]) for n in range(N)]
    low = min(num_col)
    index = max((n for n in range(N) if num_col[n] == low), key=lambda n: (logits[n], -n))
    return index, num_col, unc, min_nll, bd, agent_steps


def random_batch(gen, B, N=5, T=6, M=6, P=8, A=7):
    """Random scenes with padding, boundaries crossing the road, and agents on the candidates."""
    traj = torch.cumsum(
        torch.rand(B, N, T, 2, generator=gen, dtype=torch.float64) * torch.tensor([3.0, 2.0], dtype=torch.float64)
        - torch.tensor([0.0, 1.0], dtype=torch.float64),
        2,
    )
    traj[:, 0] = traj[:, 0] * 0.02  # a (near-)static candidate in every frame
    logits = torch.randn(B, N, generator=gen, dtype=torch.float64)
    start = torch.rand(B, M, 1, 2, generator=gen, dtype=torch.float64) * 30 - torch.tensor([5.0, 15.0], dtype=torch.float64)
    step = torch.randn(B, M, 1, 2, generator=gen, dtype=torch.float64) * 2
    pts = (
        start
        + step * torch.arange(P, dtype=torch.float64).view(1, 1, P, 1)
        + torch.randn(B, M, P, 2, generator=gen, dtype=torch.float64) * 0.3
    )
    scale = torch.rand(B, M, P, 2, generator=gen, dtype=torch.float64) * 1.5 + 0.05
    map_logits = torch.randn(B, M, 3, generator=gen, dtype=torch.float64) * 2
    map_logits[..., int(MapClass.BOUNDARY)] += 1.5  # enough confident boundaries for SparseDrive
    map_mask = torch.rand(B, M, generator=gen) > 0.2
    pos = traj[torch.arange(B)[:, None], torch.randint(0, N, (B, A), generator=gen), torch.randint(0, T, (B, A), generator=gen)]
    pos = pos + torch.randn(B, A, 2, generator=gen, dtype=torch.float64) * 2
    boxes = torch.cat(
        [
            pos,
            torch.rand(B, A, 1, generator=gen, dtype=torch.float64) * 6 - 3,
            torch.rand(B, A, 2, generator=gen, dtype=torch.float64) * 3 + 0.5,
        ],
        -1,
    )
    motion = pos[:, :, None, None] + torch.cumsum(torch.randn(B, A, 2, T + 2, 2, generator=gen, dtype=torch.float64) * 0.8, 3)
    agent_logits = torch.randn(B, A, 4, generator=gen, dtype=torch.float64)
    motion_logits = torch.randn(B, A, 2, generator=gen, dtype=torch.float64)
    agent_mask = torch.rand(B, A, generator=gen) > 0.2
    return (
        traj,
        logits,
        MapPrediction(pts, map_logits, scale),
        AgentPrediction(boxes, agent_logits, motion, motion_logits),
        map_mask,
        agent_mask,
    )


CONFIGS = {
    "vad": UCASConfig.vad(),
    "sd": UCASConfig.sparsedrive(),
    "cas": UCASConfig.cas(),
    "always_clear": UCASConfig.vad(clear_all_flagged="always", nll_threshold=4.0),
    "sd_added_contact": UCASConfig.sparsedrive(added_contact_only=True),
    "vad_added_contact_small_box": UCASConfig.vad(added_contact_only=True, ego_scale=0.8),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_batched_equals_per_frame_oracle(name):
    cfg = CONFIGS[name]
    gen = torch.Generator().manual_seed(7 + len(name))
    traj, logits, mp, ag, map_mask, agent_mask = random_batch(gen, B=6)
    sel = select_trajectory(traj, logits, mp, ag, cfg, map_mask=map_mask, agent_mask=agent_mask)
    n = lambda x: x.numpy()  # noqa: E731
    for i in range(traj.shape[0]):
        index, num_col, unc, min_nll, bd, agent_steps = oracle(
            n(traj[i]),
            n(logits[i]),
            n(mp.points[i]),
            n(mp.scale[i]),
            n(mp.logits[i]),
            n(map_mask[i]),
            n(ag.boxes[i]),
            n(ag.logits[i]),
            n(ag.motion[i]),
            n(ag.motion_logits[i]),
            n(agent_mask[i]),
            cfg,
        )
        assert int(sel.index[i]) == index
        assert sel.num_col[i].tolist() == num_col
        assert sel.unc_flag[i].tolist() == unc
        np.testing.assert_allclose(n(sel.min_nll[i]), min_nll, rtol=1e-12)
        assert sel.bd_steps[i].tolist() == bd
        assert sel.agent_hit_steps[i].tolist() == agent_steps
    # The random scenes exercise every term.
    assert sel.agent_hits.sum() > 0 and (cfg.use_boundary is False or sel.bd_steps.any())
    assert cfg.use_uncertainty is False or sel.unc_flag_raw.any()


def test_candidate_order_does_not_matter():
    """Permuting the candidates permutes every per-candidate term and keeps the chosen path."""
    gen = torch.Generator().manual_seed(3)
    traj, logits, mp, ag, map_mask, agent_mask = random_batch(gen, B=8)
    perm = torch.randperm(traj.shape[1], generator=gen)
    a = select_trajectory(traj, logits, mp, ag, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    b = select_trajectory(traj[:, perm], logits[:, perm], mp, ag, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    for name in ("num_col", "kept", "min_nll", "agent_hits", "unc_flag", "rescored_logits"):
        assert torch.equal(getattr(a, name)[:, perm], getattr(b, name)), name
    assert torch.equal(a.traj, b.traj) and torch.equal(perm[b.index], a.index)


def test_batch_of_32_mixed_cases_equals_each_frame_alone(cases):
    """No batch-size-1 assumption: 32 mixed reference + random frames, batched vs one at a time."""
    ref = reference_batch([cases[i] for i in range(0, 300, 10)] + [cases[1], cases[2]], dtype=torch.float64)
    traj, logits, mp, ag, map_mask, agent_mask = ref
    sel = select_trajectory(traj, logits, mp, ag, UCASConfig.sparsedrive(), map_mask=map_mask, agent_mask=agent_mask)
    assert traj.shape[0] == 32
    for i in range(32):
        one = select_trajectory(
            traj[i : i + 1],
            logits[i : i + 1],
            MapPrediction(mp.points[i : i + 1], mp.logits[i : i + 1], mp.scale[i : i + 1]),
            AgentPrediction(ag.boxes[i : i + 1], ag.logits[i : i + 1], ag.motion[i : i + 1], ag.motion_logits[i : i + 1]),
            UCASConfig.sparsedrive(),
            map_mask=map_mask[i : i + 1],
            agent_mask=agent_mask[i : i + 1],
        )
        for name in ("index", "num_col", "kept", "agent_hit_steps", "bd_steps", "unc_flag"):
            assert torch.equal(getattr(one, name)[0], getattr(sel, name)[i]), (i, name)
    assert len(set(sel.index.tolist())) > 1 and len(set(sel.num_col.amin(-1).tolist())) > 1


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_gives_the_cpu_result(cases):
    # Stable cases only: the GPU may round a distance on a threshold edge the other way.
    traj, logits, mp, ag, map_mask, agent_mask = reference_batch([c for c in cases if c["vad_fixed"]["stable"]])
    cpu = select_trajectory(traj, logits, mp, ag, UCASConfig.vad(), map_mask=map_mask, agent_mask=agent_mask)
    dev = torch.device("cuda")
    gpu = select_trajectory(
        traj.to(dev), logits.to(dev), mp.to(dev), ag.to(dev), UCASConfig.vad(), map_mask=map_mask.to(dev), agent_mask=agent_mask.to(dev)
    )
    for name in ("index", "num_col", "kept", "agent_hit_steps", "bd_steps", "unc_flag"):
        assert torch.equal(getattr(gpu, name).cpu(), getattr(cpu, name)), name


def test_agents_behind_can_be_left_out_of_the_agent_check():
    # A slow ego (0.5 m/step along +x) and a car starting 8 m behind at 3 m/step on the same line:
    # the car's box reaches the ego's box within the horizon, so the reference check counts hits;
    # with ignore_agents_behind=-2 the car (centre x = -8 < -2) is not considered, while a car
    # ahead of that line is still checked.
    slow = (0.5 * torch.arange(1, 7, dtype=torch.float64)).view(1, 1, 6, 1) * torch.tensor([1.0, 0.0], dtype=torch.float64)
    chaser = agents_of([[-8.0, 0.0, 0.0, 4.0, 2.0]], [[[-8.0 + 3.0 * k, 0.0] for k in range(1, 7)]])
    zero = torch.zeros(1, 1, dtype=torch.float64)
    assert int(select_trajectory(slow, zero, None, chaser, AGENTS_ONLY).agent_hits) > 0
    rear_blind = replace(AGENTS_ONLY, ignore_agents_behind=-2.0)
    assert int(select_trajectory(slow, zero, None, chaser, rear_blind).agent_hits) == 0
    parked = agents_of([[3.0, 0.0, 0.0, 4.0, 2.0]], [[[3.0, 0.0]] * 6])
    assert (
        int(select_trajectory(slow, zero, None, parked, rear_blind).agent_hits)
        == int(select_trajectory(slow, zero, None, parked, AGENTS_ONLY).agent_hits)
        > 0
    )


def test_planner_passes_ignore_agents_behind_to_its_selection():
    from uncad.model.registry import create_model
    from uncad.selection import SelectionConfig, apply_selection

    model = create_model("sparsedrive_base_tiny")
    assert model.selection_config().ignore_agents_behind is None
    apply_selection(model, SelectionConfig(ignore_agents_behind=-2.0))
    cfg = model.selection_config()
    assert cfg.ignore_agents_behind == -2.0 and cfg.use_agents and not cfg.use_boundary


# --------------------------------------------------------------------------------------------
# Added contact (added_contact_only): the stopped-ego effect. SparseDrive's box: footprint
# 4.08 x 1.73 m, x in [-1.64, 2.44], |y| <= 0.865 (centre 0.4 m ahead of the waypoint); enlarged
# x 1.2: x in [-2.048, 2.848], |y| <= 1.038.

SD_AGENTS = UCASConfig.cas()
SD_ADDED = replace(SD_AGENTS, added_contact_only=True)
STOP = torch.zeros(6, 2, dtype=torch.float64)


def _stop_and_go(speed=2.0):
    """Candidate 0 stands still, candidate 1 drives along +x; the planner prefers the stop."""
    return torch.stack([STOP, straight(1, speed)[0]])[None], torch.tensor([[1.0, 0.0]], dtype=torch.float64)


def test_stop_is_not_vetoed_by_a_car_queued_behind_or_a_truck_passing_beside():
    traj, logits = _stop_and_go()
    # A car queued 0.3 m behind the footprint (its front at x = -1.94, inside the enlarged box,
    # which reaches -2.048) and a truck 0.1 m beside it (its near side at y = 0.965 < 1.038),
    # passing at 1 m/step: both inside the margin, neither touches the footprint.
    queued = [-1.94 - 2.25, 0.0, 0.0, 4.5, 1.9]
    truck = [0.0, 0.865 + 0.1 + 1.25, 0.0, 10.0, 2.5]
    ag = agents_of([queued, truck], [[queued[:2]] * 6, [[truck[0] + k, truck[1]] for k in range(1, 7)]])
    ref = select_trajectory(traj, logits, None, ag, SD_AGENTS)
    # Both neighbours "hit" the stop at every step; the moving plan only grazes the truck's
    # margin while it overtakes it, so the reference picks the moving plan.
    assert ref.agent_hits[0].tolist() == [12, 6] and int(ref.index) == 1
    added = select_trajectory(traj, logits, None, ag, SD_ADDED)
    assert added.agent_hits[0].tolist() == [0, 0] and int(added.index) == 0  # the stop stands


def test_a_car_on_the_path_still_vetoes_a_moving_candidate():
    traj, logits = _stop_and_go()
    logits = -logits  # now the planner prefers driving on
    parked = [12.0, 0.0, 0.0, 4.5, 1.9]  # on the moving candidate's path, far from the standing ego
    ag = agents_of([parked], [[parked[:2]] * 6])
    ref = select_trajectory(traj, logits, None, ag, SD_AGENTS)
    added = select_trajectory(traj, logits, None, ag, SD_ADDED)
    assert ref.agent_hits[0, 1] > 0 and torch.equal(added.agent_hit_steps, ref.agent_hit_steps)
    assert int(added.index) == int(ref.index) == 0
    # Two moving candidates, one into the car and one a lane to the left: the free one is kept.
    two = straight(2, lateral=3.5)[None]
    sel = select_trajectory(two, torch.tensor([[1.0, 0.0]], dtype=torch.float64), None, ag, SD_ADDED)
    assert sel.agent_hits[0, 0] > 0 and sel.agent_hits[0, 1] == 0 and int(sel.index) == 1


def test_driving_into_a_car_queued_inside_the_margin_is_still_vetoed():
    # A car 0.3 m ahead of the footprint (rear at x = 2.74 < 2.848): the standing ego's enlarged
    # box touches it, its footprint does not. The moving candidate's footprint runs into it (a
    # contact the stop does not have), the stop's footprint does not.
    traj, logits = _stop_and_go()
    logits = -logits
    ahead = [2.74 + 2.25, 0.0, 0.0, 4.5, 1.9]
    ag = agents_of([ahead], [[ahead[:2]] * 6])
    ref = select_trajectory(traj, logits, None, ag, SD_AGENTS)
    # The reference charges the stop at all 6 steps and the moving plan only while it overlaps
    # the car (steps 1-4, it then "passes through"): it picks driving into the car ahead.
    assert ref.agent_hits[0].tolist() == [6, 4] and int(ref.index) == 1
    added = select_trajectory(traj, logits, None, ag, SD_ADDED)
    assert added.agent_hits[0].tolist() == [0, 4] and int(added.index) == 0


def test_contact_a_standing_ego_would_have_is_charged_to_no_candidate():
    # A car closing from behind at 3 m/step (centre -8 + 3k, 4 m long) drives through the
    # standing ego at steps 2-4. A slow candidate (0.5 m/step) overlaps it at steps 2-5; at step 5
    # only because it moved ahead into the car's path: that step alone is charged.
    slow = torch.stack([STOP, straight(1, 0.5)[0]])[None]
    chaser = [-8.0, 0.0, 0.0, 4.0, 2.0]
    ag = agents_of([chaser], [[[-8.0 + 3.0 * k, 0.0] for k in range(1, 7)]])
    zero = torch.zeros(1, 2, dtype=torch.float64)
    ref = select_trajectory(slow, zero, None, ag, SD_AGENTS)
    assert ref.agent_hit_steps[0].tolist() == [[0, 1, 1, 1, 0, 0], [0, 1, 1, 1, 1, 0]]
    added = select_trajectory(slow, zero, None, ag, SD_ADDED)
    assert added.agent_hit_steps[0].tolist() == [[0] * 6, [0, 0, 0, 0, 1, 0]]


def test_a_standing_candidate_never_collides_with_added_contact():
    gen = torch.Generator().manual_seed(11)
    traj, logits, mp, ag, map_mask, agent_mask = random_batch(gen, B=16)
    traj[:, 0] = 0.0  # candidate 0 stands still in every frame
    for cfg in (UCASConfig.vad(added_contact_only=True), UCASConfig.sparsedrive(added_contact_only=True)):
        sel = select_trajectory(traj, logits, mp, ag, cfg, map_mask=map_mask, agent_mask=agent_mask)
        ref = select_trajectory(traj, logits, mp, ag, replace(cfg, added_contact_only=False), map_mask=map_mask, agent_mask=agent_mask)
        assert (sel.agent_hits[:, 0] == 0).all() and (ref.agent_hits[:, 0] > 0).any()
        # Added contact only removes hits, never adds one.
        assert (sel.agent_hit_steps <= ref.agent_hit_steps).all() and (sel.agent_hits < ref.agent_hits).any()


def test_added_contact_only_is_validated():
    with pytest.raises(ConfigError, match="added_contact_only"):
        UCASConfig(added_contact_only="yes")
    assert UCASConfig.vad().added_contact_only is False and UCASConfig.sparsedrive().added_contact_only is False


def test_planners_select_with_added_contact_by_default_and_the_reference_stays_reachable():
    from uncad.model.registry import create_model
    from uncad.selection import PLANNER_DEFAULTS, SelectionConfig, apply_selection, load_selection

    for name in ("vad_uncad_tiny", "sparsedrive_uncad_tiny", "sparsedrive_base_tiny"):
        model = create_model(name)
        cfg = model.selection_config()
        assert cfg.added_contact_only and cfg.use_agents
        assert load_selection("", ["added_contact_only=false"]) == SelectionConfig(added_contact_only=False)  # the flag form
        assert cfg.lane_keep == 1.0
        # the authors' rule: every planner default set back to the preset's value (the items
        # docs/ucas.md spells out are checked in tests/test_selection.py)
        fam = "vad" if name.startswith("vad") else "sparsedrive"
        family = UCASConfig.vad() if fam == "vad" else UCASConfig.sparsedrive()
        apply_selection(model, SelectionConfig(**{k: getattr(family, k) for k in PLANNER_DEFAULTS[fam]}))
        ref = model.selection_config()
        # The reference setting is exactly the preset (with CAS's map checks off for the baseline).
        assert replace(ref, use_uncertainty=family.use_uncertainty, use_boundary=family.use_boundary) == family


def _boundary_map(*lines) -> MapPrediction:
    """Confident boundaries, each a straight polyline of 20 points from (x0, y0) to (x1, y1)."""
    pts = torch.stack([torch.stack([torch.linspace(x0, x1, 20), torch.linspace(y0, y1, 20)], -1) for x0, y0, x1, y1 in lines])[None]
    logits = torch.tensor([[-5.0, -5.0, 5.0]]).expand(1, len(lines), 3).clone()
    return MapPrediction(points=pts, logits=logits, scale=torch.full_like(pts, 0.3))


def _straight(*lateral) -> torch.Tensor:
    """[1, N, 6, 2] candidates at 3 m/s, each along y = lateral."""
    x = torch.arange(1, 7, dtype=torch.float32) * 1.5
    return torch.stack([torch.stack([x, torch.full_like(x, y)], -1) for y in lateral])[None]


def test_footprint_boundary_test_flags_a_kerb_inside_the_car_not_one_beside_it():
    cfg = UCASConfig.vad(use_uncertainty=False, use_agents=False, boundary_footprint=True)
    logits = torch.tensor([[1.0, 0.0]])
    # A kerb along y = -2.0 from x = 3 m on: candidate 0 (y = 0) keeps its footprint (half width
    # 0.925 m) clear of it; candidate 1 (y = -1.5) puts the kerb inside its footprint once it
    # reaches it (the box, centre 0.4 m ahead, spans x +- 2.04 m).
    traj = _straight(0.0, -1.5)
    sel = select_trajectory(traj, logits, _boundary_map((3.0, -2.0, 40.0, -2.0)), None, cfg)
    assert not sel.bd_dist_steps[0, 0].any() and not sel.bd_cross_steps.any()
    # waypoints at x = 1.5, 3, 4.5, ...: the box reaches x = 3 from the first one on
    assert sel.bd_dist_steps[0, 1].tolist() == [True] * 6
    assert sel.index.item() == 0
    # The reference's distance test at 0.5 m misses a kerb 0.8 m beside the waypoints that the
    # footprint holds; the footprint test flags it.
    traj = _straight(0.0)
    kerb = _boundary_map((3.0, -0.8, 40.0, -0.8))
    assert not select_trajectory(
        traj, logits[:, :1], kerb, None, replace(cfg, boundary_footprint=False, boundary_distance=0.5)
    ).bd_steps.any()
    assert select_trajectory(traj, logits[:, :1], kerb, None, cfg).bd_dist_steps[0, 0].all()
    # A kerb 1.2 m beside: outside the footprint (no flag), inside the authors' 1.65 m (flags).
    kerb = _boundary_map((3.0, -1.2, 40.0, -1.2))
    assert not select_trajectory(traj, logits[:, :1], kerb, None, cfg).bd_steps.any()
    far = select_trajectory(traj, logits[:, :1], kerb, None, replace(cfg, boundary_footprint=False, boundary_distance=1.65))
    assert far.bd_steps[0, 0, 1:].all()  # from x = 3 m on (the first waypoint is 1.9 m from the kerb's start)


def test_footprint_boundary_test_ignores_the_kerb_the_standing_car_already_touches():
    cfg = UCASConfig.vad(use_uncertainty=False, use_agents=False, boundary_footprint=True)
    # A kerb inside the standing car's footprint (x from -1.5 to 2.4 m at y = -0.8): no plan can
    # leave it, so neither standing still nor driving ahead is flagged for it ...
    kerb = (-1.5, -0.8, 2.4, -0.8)
    traj = torch.cat([torch.zeros(1, 1, 6, 2), _straight(0.0)], 1)
    sel = select_trajectory(traj, torch.tensor([[0.0, 1.0]]), _boundary_map(kerb), None, cfg)
    assert not sel.bd_steps.any() and sel.index.item() == 1
    # ... while the same kerb continued ahead (x = 3 ... 40 m) flags the candidate driving along it.
    sel = select_trajectory(traj, torch.tensor([[0.0, 1.0]]), _boundary_map(kerb, (3.0, -0.8, 40.0, -0.8)), None, cfg)
    assert not sel.bd_steps[0, 0].any() and sel.bd_steps[0, 1].all() and sel.index.item() == 0
    # Batched equals one by one, and masked elements are no boundary.
    m2 = _boundary_map((3.0, -0.8, 40.0, -0.8), (3.0, 5.0, 40.0, 5.0))
    # The study parameters of uncad.footprint: without ignoring the standing car's kerb it flags
    # both candidates from the first step; a footprint shrunk by 0.3 m misses the kerb 0.8 m beside.
    from uncad.footprint import footprint_boundary_steps

    k = _boundary_map(kerb)
    yaw = torch.zeros(1, 2, 6)
    raw = footprint_boundary_steps(traj, yaw, k.points, torch.ones(1, 1, dtype=torch.bool), 4.084, 1.85, 0.4, ignore_standing=False)
    assert raw[0, 0].all() and raw[0, 1, 0]
    assert not footprint_boundary_steps(traj, yaw, k.points, torch.ones(1, 1, dtype=torch.bool), 4.084, 1.85, 0.4, -0.3, False).any()
    both = select_trajectory(
        traj.expand(2, -1, -1, -1),
        torch.zeros(2, 2),
        MapPrediction(m2.points.expand(2, -1, -1, -1), m2.logits.expand(2, -1, -1), m2.scale.expand(2, -1, -1, -1)),
        None,
        cfg,
        map_mask=torch.tensor([[True, True], [False, True]]),
    )
    assert both.bd_steps[0, 1].all() and not both.bd_steps[1].any()


def test_boundary_footprint_is_validated_and_off_in_the_presets():
    assert not UCASConfig.vad().boundary_footprint and not UCASConfig.sparsedrive().boundary_footprint
    with pytest.raises(ConfigError, match=r"^UCASConfig.boundary_footprint: expected True or False, got 'yes'$"):
        UCASConfig(boundary_footprint="yes")
