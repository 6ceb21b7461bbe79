"""Lane keeping from the predicted map (``uncad.lane_keep``, the selection's ``lane_keep``):
hand-built lanes whose answer is known, the selection scoring the moved candidates, and real
val samples where the predicted lane must bring plans towards the true one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import uncad.lane_keep as lk
from uncad.config import repo_root
from uncad.data.sources import collate_fn_of
from uncad.errors import ConfigError, ContractError
from uncad.predictions import MapPrediction
from uncad.scene import MapClass
from uncad.scoring import load_data_for, load_planner
from uncad.select import UCASConfig, select_trajectory

T = 6
OFF = UCASConfig(use_uncertainty=False, use_boundary=False, use_agents=False)


def line(y0: float, y1: float | None = None, x0: float = -10.0, x1: float = 60.0, n: int = 20) -> torch.Tensor:
    """A polyline ``[n, 2]`` from (x0, y0) to (x1, y1)."""
    t = torch.linspace(0, 1, n)
    return torch.stack([x0 + (x1 - x0) * t, y0 + ((y0 if y1 is None else y1) - y0) * t], -1)


def map_of(*elements, scale: float | None = None) -> MapPrediction:
    """``(polyline, MapClass, score)`` items -> a one-sample MapPrediction."""
    pts = torch.stack([e[0] for e in elements])[None]
    p = torch.full((1, len(elements), 3), 1e-4)
    for i, (_, cls, score) in enumerate(elements):
        p[0, i, cls] = score
    b = None if scale is None else torch.full_like(pts, scale)
    return MapPrediction(points=pts, logits=torch.logit(p), scale=b)


def straight(speed: float = 10.0, y: float = 0.0) -> torch.Tensor:
    t = torch.arange(1, T + 1) * 0.5
    return torch.stack([speed * t, torch.full((T,), y)], -1)[None, None]  # [1, 1, T, 2]


def test_a_straight_plan_moves_to_the_middle_of_its_lane():
    lane = map_of((line(2.0), MapClass.DIVIDER, 0.9), (line(-1.5), MapClass.BOUNDARY, 0.9))
    out = lk.lane_keep(straight(), lane, max_shift=1.0, ramp=1.5)
    ramp = torch.tensor([1 / 3, 2 / 3, 1, 1, 1, 1])
    torch.testing.assert_close(out[0, 0, :, 1], 0.25 * ramp)
    torch.testing.assert_close(out[0, 0, :, 0], straight()[0, 0, :, 0])  # the timing along the path stays
    # already in the middle: nothing moves; a plan on the left of the middle moves right
    torch.testing.assert_close(lk.lane_keep(straight(y=0.25), lane, 1.0), straight(y=0.25))
    torch.testing.assert_close(lk.lane_keep(straight(y=1.0), lane, 1.0, ramp=0.5)[0, 0, 1:, 1], torch.full((T - 1,), 0.25))


def test_the_move_follows_each_waypoints_own_normal_on_a_curve():
    """A 90-degree arc of radius 20 m between two concentric lines 1.6 m and 2.0 m away: every
    waypoint moves 0.2 m outwards, along its radius."""
    r, a = 20.0, torch.linspace(0.05, 1.5, 40)

    def arc(radius):  # turning left around (0, 20)
        return torch.stack([radius * torch.sin(a), 20 - radius * torch.cos(a)], -1)

    lane = map_of((arc(r - 1.6), MapClass.DIVIDER, 0.9), (arc(r + 2.0), MapClass.BOUNDARY, 0.9))
    ang = torch.arange(1, T + 1) * 0.2
    traj = torch.stack([r * torch.sin(ang), 20 - r * torch.cos(ang)], -1)[None, None]
    out = lk.lane_keep(traj, lane, max_shift=1.0, ramp=0.5)
    radius = torch.linalg.vector_norm(out[0, 0] - torch.tensor([0.0, 20.0]), dim=-1)
    # the step-direction normal differs from the true radius by half a step's angle: cos(0.1)
    torch.testing.assert_close(radius, torch.full((T,), r + 0.2), atol=0.01, rtol=0)


def test_a_kerb_across_the_path_is_no_side(monkeypatch):
    """A boundary crossing the path at 45 degrees (an intersection's far kerb) is 1 m to the right
    of the waypoint at x = 19 along its normal, but it is no lane side."""
    kerb = map_of((line(-5.0, 5.0, x0=15.0, x1=25.0), MapClass.BOUNDARY, 0.9))
    plan = straight(speed=38.0 / 3)  # waypoints at 6.3, 12.7, 19, 25.3, ... m
    torch.testing.assert_close(lk.lane_keep(plan, kerb, 1.0, ramp=0.5), plan)
    monkeypatch.setattr(lk, "PARALLEL", 0.0)  # without the rule the kerb pushes the plan left
    moved = lk.lane_keep(plan, kerb, 1.0, ramp=0.5)
    assert moved[0, 0, 2, 1] == pytest.approx(lk.HALF_LANE - 1.0, abs=1e-4)


def test_one_side_only_keeps_half_a_lane_from_it():
    near = map_of((line(1.0), MapClass.DIVIDER, 0.9))
    out = lk.lane_keep(straight(), near, max_shift=1.0, ramp=0.5)
    torch.testing.assert_close(out[0, 0, :, 1], torch.full((T,), 1.0 - lk.HALF_LANE))
    far = map_of((line(-2.5), MapClass.BOUNDARY, 0.9))
    torch.testing.assert_close(lk.lane_keep(straight(), far, 1.0), straight())
    # two lines too far apart for one lane (a road with no divider seen): no move either
    wide = map_of((line(4.0), MapClass.BOUNDARY, 0.9), (line(-2.0), MapClass.BOUNDARY, 0.9))
    torch.testing.assert_close(lk.lane_keep(straight(), wide, 1.0), straight())


def test_low_scores_crossings_masked_and_uncertain_points_are_no_sides():
    def moved(m, **kw):
        return not torch.equal(lk.lane_keep(straight(), m, 1.0, ramp=0.5, **kw), straight())

    assert moved(map_of((line(1.0), MapClass.DIVIDER, 0.9)))
    assert not moved(map_of((line(1.0), MapClass.DIVIDER, 0.3)))
    assert not moved(map_of((line(1.0), MapClass.PED_CROSSING, 0.9)))
    assert not moved(map_of((line(1.0), MapClass.DIVIDER, 0.9)), map_mask=torch.tensor([[False]]))
    sure, unsure = map_of((line(1.0), MapClass.DIVIDER, 0.9), scale=0.3), map_of((line(1.0), MapClass.DIVIDER, 0.9), scale=2.0)
    assert moved(sure, max_b=1.0) and moved(unsure) and not moved(unsure, max_b=1.0)


def test_the_shift_is_clipped_and_zero_is_the_identity():
    lane = map_of((line(3.6), MapClass.DIVIDER, 0.9), (line(-0.2), MapClass.BOUNDARY, 0.9))  # centre 1.7 m left
    plan = straight()
    assert lk.lane_keep(plan, lane, 0.0) is plan
    out = lk.lane_keep(plan, lane, 0.5, ramp=0.5)
    torch.testing.assert_close(out[0, 0, :, 1], torch.full((T,), 0.5))
    empty = MapPrediction(points=torch.zeros(1, 0, 20, 2), logits=torch.zeros(1, 0, 3))
    assert lk.lane_keep(plan, empty, 1.0) is plan


def test_batched_over_samples_and_candidates():
    lanes = [
        map_of((line(2.0), MapClass.DIVIDER, 0.9), (line(-1.5), MapClass.BOUNDARY, 0.9)),
        map_of((line(1.0), MapClass.DIVIDER, 0.9), (line(-3.0), MapClass.BOUNDARY, 0.9)),
    ]
    both = MapPrediction(points=torch.cat([m.points for m in lanes]), logits=torch.cat([m.logits for m in lanes]))
    plans = torch.cat([torch.cat([straight(), straight(y=0.5), straight(speed=3.0)], 1)] * 2)  # [2, 3, T, 2]
    out = lk.lane_keep(plans, both, 1.0)
    for b in range(2):
        for n in range(3):
            torch.testing.assert_close(out[b, n], lk.lane_keep(plans[b : b + 1, n : n + 1], lanes[b], 1.0)[0, 0])


def test_a_standing_or_creeping_candidate_is_not_moved_sideways():
    """A car moves sideways only as it drives: standing still, it stays; creeping 4 cm per step,
    it moves at most 0.3 m per metre driven."""
    lane = map_of((line(2.5), MapClass.DIVIDER, 0.9), (line(-0.5), MapClass.BOUNDARY, 0.9))  # centre 1 m left
    still = torch.zeros(1, 1, T, 2)
    torch.testing.assert_close(lk.lane_keep(still, lane, 1.0), still)
    creep = straight(speed=0.08)
    moved = lk.lane_keep(creep, lane, 1.0, ramp=0.5)
    driven = 0.04 * torch.arange(1, T + 1)
    torch.testing.assert_close(moved[0, 0, :, 1], lk.LATERAL_PER_METRE * driven)


def test_a_path_that_turns_then_stops_keeps_its_last_heading():
    """A path that turns to +y and then stands: the standing waypoints take the heading of the last
    step, so their normal points to -x, not along the road."""
    traj = torch.tensor([[[[2.0, 0.0], [4.0, 1.0], [5.0, 3.0], [5.0, 5.0], [5.0, 5.01], [5.0, 5.02]]]])
    u, n = lk.path_normals(traj)
    torch.testing.assert_close(u[0, 0, 3:], torch.tensor([[0.0, 1.0]] * 3))
    torch.testing.assert_close(n[0, 0, 3:], torch.tensor([[-1.0, 0.0]] * 3))
    _, n0 = lk.path_normals(torch.zeros(1, 1, T, 2))  # nothing driven at all: the ego's heading
    torch.testing.assert_close(n0[0, 0], torch.tensor([[0.0, 1.0]] * T))


def test_samples_with_different_or_no_sides_in_one_batch():
    """One sample with a lane, one whose only element is masked, one with a single low-score line:
    each as alone (the padded segment slots of the others never count); an empty batch passes."""
    pts = torch.stack([torch.stack([line(2.0), line(-1.5)]), torch.stack([line(1.0), line(-1.0)]), torch.stack([line(1.0), line(-9.0)])])
    p = torch.full((3, 2, 3), 1e-4)
    p[0, 0, MapClass.DIVIDER] = p[0, 1, MapClass.BOUNDARY] = 0.9
    p[1, 0, MapClass.DIVIDER] = p[1, 1, MapClass.DIVIDER] = 0.9
    p[2, 0, MapClass.DIVIDER] = 0.2
    m = MapPrediction(points=pts, logits=torch.logit(p))
    mask = torch.tensor([[True, True], [True, False], [True, True]])
    out = lk.lane_keep(torch.cat([straight()] * 3), m, 1.0, ramp=0.5, map_mask=mask)
    torch.testing.assert_close(out[0, 0, :, 1], torch.full((T,), 0.25))
    torch.testing.assert_close(out[1, 0, :, 1], torch.full((T,), 1.0 - lk.HALF_LANE))  # only the unmasked line at +1 m
    torch.testing.assert_close(out[2], straight()[0])
    empty = torch.zeros(0, 1, T, 2)
    assert lk.lane_keep(empty, MapPrediction(points=pts[:0], logits=p[:0].logit()), 1.0) is empty


def test_a_segment_counts_only_where_both_its_points_are_confident():
    lane = map_of((line(1.0), MapClass.DIVIDER, 0.9), scale=0.3)
    scale = lane.scale.clone()
    scale[0, 0, 2:, :] = 2.0  # uncertain from x = -2.6 m on: every waypoint's crossing is there
    unsure_far = MapPrediction(points=lane.points, logits=lane.logits, scale=scale)
    torch.testing.assert_close(lk.lane_keep(straight(), unsure_far, 1.0, max_b=1.0), straight())
    assert not torch.equal(lk.lane_keep(straight(), lane, 1.0, max_b=1.0), straight())


def test_the_selection_picks_what_it_moved_on_random_scenes():
    g = torch.Generator().manual_seed(3)
    B, N, M, P = 8, 6, 12, 10
    traj = torch.cumsum(torch.rand(B, N, T, 2, generator=g) * torch.tensor([4.0, 0.6]) - torch.tensor([0.0, 0.3]), 2)
    pts = torch.rand(B, M, 1, 2, generator=g) * torch.tensor([40.0, 12.0]) - torch.tensor([5.0, 6.0])
    pts = pts + torch.arange(P).view(1, 1, P, 1) * torch.tensor([3.0, 0.0]) + torch.randn(B, M, P, 2, generator=g) * 0.1
    m = MapPrediction(points=pts, logits=torch.randn(B, M, 3, generator=g) * 2, scale=torch.rand(B, M, P, 2, generator=g) + 0.1)
    logits = torch.randn(B, N, generator=g)
    cfg = UCASConfig(use_agents=False, lane_keep=1.0)
    sel = select_trajectory(traj, logits, m, None, cfg)
    moved = lk.lane_keep(traj, m, 1.0, 3.0)
    assert not torch.equal(moved, traj)
    torch.testing.assert_close(sel.traj, moved[torch.arange(B), sel.index])
    # the checks saw the moved candidates: the same as selecting among them with lane keeping off
    plain = select_trajectory(moved, logits, m, None, UCASConfig(use_agents=False))
    assert torch.equal(plain.index, sel.index) and torch.equal(plain.num_col, sel.num_col)


def test_the_selection_scores_the_moved_candidates():
    """A plan 0.4 m from the kerb is flagged by the boundary check (0.5 m); moved into its lane it
    is not, so it is selected, moved, while the same rule without lane keeping takes the other."""
    lane = map_of((line(2.0, n=141), MapClass.DIVIDER, 0.9), (line(-1.5, n=141), MapClass.BOUNDARY, 0.9))  # points 0.5 m apart
    cands = torch.cat([straight(y=-1.1), straight(speed=4.0, y=0.25)], 1)  # the first is preferred
    logits = torch.tensor([[2.0, 1.0]])
    rule = UCASConfig(use_uncertainty=False, use_agents=False, boundary_distance=0.5)
    plain = select_trajectory(cands, logits, lane, None, rule)
    assert plain.index.item() == 1 and plain.bd_steps[0, 0, 1:].all()
    kept = select_trajectory(cands, logits, lane, None, UCASConfig(**{**rule.__dict__, "lane_keep": 1.0, "lane_keep_ramp": 0.5}))
    assert kept.index.item() == 0 and not kept.bd_steps[0, 0].any()
    torch.testing.assert_close(kept.traj[0, 1:, 1], torch.full((T - 1,), -0.1))  # (the first step's heading is tilted)
    # the top-score rule moves its pick too; the input tensor is not modified
    top = select_trajectory(cands, logits, lane, None, UCASConfig(**{**OFF.__dict__, "lane_keep": 1.0}))
    assert top.index.item() == 0 and top.traj[0, -1, 1] == pytest.approx(-0.1) and cands[0, 0, -1, 1] == pytest.approx(-1.1)


def test_lane_keeping_without_a_map_or_with_bad_settings_fails_in_one_line():
    with pytest.raises(ContractError, match=r"^select_trajectory.map_pred: expected a MapPrediction for lane_keep > 0, got None$"):
        select_trajectory(straight(), torch.zeros(1, 1), None, None, UCASConfig(**{**OFF.__dict__, "lane_keep": 1.0}))
    for key, value in [
        ("lane_keep", -1.0),
        ("lane_keep", True),
        ("lane_keep_ramp", 0.0),
        ("lane_keep_max_b", float("nan")),
        ("lane_keep_ramp", True),
    ]:
        with pytest.raises(ConfigError, match=rf"^UCASConfig.{key}: expected a finite number"):
            UCASConfig(**{key: value})
    lane = map_of((line(2.0), MapClass.DIVIDER, 0.9))
    on = UCASConfig(**{**OFF.__dict__, "lane_keep": 1.0})
    no_scale = MapPrediction(points=lane.points, logits=lane.logits)
    with pytest.raises(ContractError, match=r"^select_trajectory.map_pred.scale: expected Laplace scales for lane_keep_max_b"):
        select_trajectory(straight(), torch.zeros(1, 1), no_scale, None, UCASConfig(**{**on.__dict__, "lane_keep_max_b": 1.0}))
    two_classes_rows = MapPrediction(points=lane.points, logits=torch.zeros(1, 2, 3))
    with pytest.raises(ContractError, match=r"^select_trajectory.map_pred.logits: expected shape \[1, 1, 3\], got \[1, 2, 3\]$"):
        select_trajectory(straight(), torch.zeros(1, 1), two_classes_rows, None, on)
    with pytest.raises(ContractError, match=r"^select_trajectory.map_pred.points: expected shape"):
        select_trajectory(torch.cat([straight()] * 2), torch.zeros(2, 1), lane, None, on)
    with pytest.raises(ConfigError, match=r"^lane_keep.ramp: expected seconds > 0"):
        lk.lane_keep(straight(), lane, 1.0, ramp=-1.0)


@pytest.fixture(scope="module")
def real_val_plans():
    folder = repo_root() / "checkpoints" / "sparsedrive_uncad"
    samples = load_data_for([folder], "real-val")
    planner = load_planner(folder)[0].eval()
    with torch.no_grad():
        inputs, _ = collate_fn_of(samples)(samples)
        out = planner(inputs)
    cand, _ = out.plan.for_command(inputs.command)
    return samples, cand, out.map


def _gt_map(samples) -> MapPrediction:
    m = max(len(s.targets.map_cls) for s in samples)
    p = max(s.targets.map_points.shape[1] for s in samples)
    pts = torch.zeros(len(samples), m, p, 2)
    logits = torch.full((len(samples), m, 3), -20.0)
    for i, s in enumerate(samples):
        k = len(s.targets.map_cls)
        pts[i, :k] = torch.from_numpy(np.asarray(s.targets.map_points, np.float32))
        logits[i, torch.arange(k), torch.as_tensor(s.targets.map_cls, dtype=torch.long)] = 20.0
    return MapPrediction(points=pts, logits=logits)


def test_on_real_val_the_predicted_lane_moves_plans_towards_the_true_lane_centre(real_val_plans):
    """Real data: every candidate of the shipped SparseDrive+UncAD on real-val, moved by its own
    predicted map. Measured against the GT map's lane (both sides seen), the waypoints end
    nearer its centre on average, and where the move is large it is mostly the right way."""
    samples, cand, pred_map = real_val_plans
    gt = _gt_map(samples)

    def gt_offset(traj):
        left, right, _ = lk.lane_sides(traj, gt)
        lane = torch.isfinite(left) & torch.isfinite(right) & ((left - right) <= lk.MAX_WIDTH) & ((left - right) >= lk.MIN_WIDTH)
        return (left + right) / 2, lane

    before, lane = gt_offset(cand)
    moved = lk.lane_keep(cand, pred_map, max_shift=1.0, ramp=1.5)
    after, lane_after = gt_offset(moved)
    both = lane & lane_after
    assert both.float().mean() > 0.3  # the GT lane is seen on both sides for a third of the waypoints
    assert after[both].abs().mean() < 0.9 * before[both].abs().mean()
    shift = ((moved - cand) * lk.path_normals(cand)[1]).sum(-1)
    big = both & (shift.abs() > 0.3)
    assert big.sum() > 100
    right_way = (torch.sign(shift) == torch.sign(before))[big].float().mean()
    assert right_way > 0.7


def test_closed_loop_from_a_start_beside_the_lane_on_a_real_log(tmp_path):
    """Real data, closed loop: the shipped VAD baseline started 1 m left of the AV2 val log's
    start keeps the offset and hits the vehicles beside its lane (docs/closed_loop.md's strip);
    with lane keeping from its own predicted map it drives the same 6 s without contact."""
    import json

    from uncad.cli import main

    base = ["closed-loop", str(repo_root() / "checkpoints" / "vad_base"), "--data", "real-val", "--limit", "1", "--no-figures"]
    base += ["--perturb", "design=grid lateral=1 start=1 seconds=6"]
    rows = {}
    for lane in ("0", "1.0"):
        out = tmp_path / f"lane_{lane}"
        assert main(base + ["--out", str(out), "--selection", f"lane_keep={lane}"]) == 0
        (rows[lane],) = json.loads((out / "report.json").read_text())["scenes"]
    assert rows["0"]["at_fault_collisions"] >= 2 and rows["0"]["score"] == 0.0
    assert rows["1.0"]["at_fault_collisions"] == 0 and rows["1.0"]["score"] > 0.9
    assert rows["1.0"]["distance"] == pytest.approx(rows["0"]["distance"], abs=1.0)  # the same progress: it steered, not braked
