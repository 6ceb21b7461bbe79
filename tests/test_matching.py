"""Permutation-equivalent Hungarian matching of map elements (uncad.model.matching)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.errors import ContractError
from uncad.geometry import resample_polyline
from uncad.model.matching import MatchConfig, equivalent_orders, match_map
from uncad.scene import MapClass, ROI_X, ROI_Y

ROI = (ROI_X, ROI_Y)
P = 20


def _line(x0, y0, x1, y1, p=P):
    return torch.tensor(resample_polyline(np.array([[x0, y0], [x1, y1]]), p), dtype=torch.float32)


def _ring(cx, cy, half, p=P):
    """Square crossing outline with the first point repeated at the end (the builder's layout)."""
    sq = np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half], [cx - half, cy - half]])
    return torch.tensor(resample_polyline(sq, p), dtype=torch.float32)


def _confident_logits(classes, q):
    logits = torch.full((1, q, 3), -5.0)
    for i, c in enumerate(classes):
        logits[0, i, c] = 5.0
    return logits


def test_equivalent_orders_counts_and_content():
    line, ring = _line(-10, 0, 10, 0), _ring(5, 5, 2)
    distinct = torch.randn(P, 2)  # a ring given as P distinct points (no repeated endpoint)
    pts = torch.stack([line, ring, distinct])
    orders, valid = equivalent_orders(pts, torch.tensor([False, True, True]))
    assert orders.shape == (3, 2 * P, P, 2)
    assert valid.sum(-1).tolist() == [2, 2 * (P - 1), 2 * P]
    assert torch.equal(orders[0, 0], line) and torch.equal(orders[0, 1], line.flip(0))
    # Ring orders with a repeated endpoint stay closed and are all different.
    ring_orders = orders[1][valid[1]]
    assert torch.equal(ring_orders[:, 0], ring_orders[:, -1])
    assert len({tuple(o.flatten().tolist()) for o in ring_orders}) == 2 * (P - 1)
    # Each is a cyclic shift (in one of two directions) of the distinct points.
    d_orders = orders[2][valid[2]]
    assert len({tuple(o.flatten().tolist()) for o in d_orders}) == 2 * P
    for o in d_orders:
        start = int((distinct - o[0]).norm(dim=-1).argmin())
        fwd = distinct.roll(-start, 0)
        bwd = torch.cat([distinct[start : start + 1], distinct[:start].flip(0), distinct[start + 1 :].flip(0)])
        assert torch.equal(o, fwd) or torch.equal(o, bwd)


def _match_one(pred_pts, pred_cls, gt_pts, gt_cls):
    q = pred_pts.shape[0]
    return match_map(
        pred_pts.unsqueeze(0),
        _confident_logits(pred_cls, q),
        gt_pts.unsqueeze(0),
        torch.tensor([gt_cls]),
        torch.ones(1, len(gt_cls), dtype=torch.bool),
        ROI,
    )


def test_reversed_open_gt_is_matched_in_predicted_order():
    a, b = _line(-20, -5, 20, -5), _line(-20, 6, 25, 8)
    pred = torch.stack([a, b])
    gt = torch.stack([b.flip(0), a.flip(0)])  # swapped and both reversed
    m = _match_one(pred, [0, 2], gt, [2, 0])
    order = m.pred.argsort()
    assert m.gt[order].tolist() == [1, 0]
    assert torch.allclose(m.target[order], pred)


@pytest.mark.parametrize("shift", [0, 3, 11, 18])
@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("repeated", [True, False])
def test_cyclically_shifted_crossing_is_matched_in_predicted_order(shift, reverse, repeated):
    """Rings with the first point repeated at the end (P - 1 distinct points) or P distinct."""
    ring = _ring(4, -3, 2.5) if repeated else _ring(4, -3, 2.5, p=P + 1)[:-1]
    body = ring[:-1].roll(-shift, 0) if repeated else ring.roll(-shift, 0)
    if reverse:
        body = torch.cat([body[:1], body[1:].flip(0)])
    gt_ring = torch.cat([body, body[:1]]) if repeated else body
    divider = _line(-25, 10, 25, 10)
    pred = torch.stack([divider, ring])
    m = _match_one(pred, [0, 1], torch.stack([gt_ring, divider.flip(0)]), [1, 0])
    order = m.pred.argsort()
    assert m.gt[order].tolist() == [1, 0]
    assert torch.allclose(m.target[order], pred, atol=1e-5)


def test_open_polyline_is_not_cycled():
    """An open divider only matches its two directions, never a rotated start point."""
    line = _line(-20, 0, 20, 0)
    shifted = line.roll(-5, 0)
    m = _match_one(shifted.unsqueeze(0), [0], line.unsqueeze(0), [0])
    target = m.target[0]
    assert torch.equal(target, line) or torch.equal(target, line.flip(0))


def test_class_cost_breaks_geometric_ties():
    """Two identical geometries: the query whose class agrees gets the GT element."""
    line = _line(-10, 2, 10, 2)
    pred = torch.stack([line, line])
    m = _match_one(pred, [2, 0], line.unsqueeze(0), [0])
    assert m.pred.tolist() == [1]


def test_padding_and_empty_samples():
    line = _line(-10, 2, 10, 2)
    pts = torch.stack([line, line + 3]).unsqueeze(0).repeat(3, 1, 1, 1)  # [3, 2, P, 2]
    gt_pts = torch.zeros(3, 2, P, 2)
    gt_pts[0, 0], gt_pts[2, :] = line, torch.stack([line + 3, line])
    gt_mask = torch.tensor([[True, False], [False, False], [True, True]])
    m = match_map(pts, torch.zeros(3, 2, 3), gt_pts, torch.zeros(3, 2, dtype=torch.long), gt_mask, ROI)
    pairs = sorted(zip(m.batch.tolist(), m.pred.tolist(), m.gt.tolist()))
    assert pairs == [(0, 0, 0), (2, 0, 1), (2, 1, 0)]
    none = match_map(pts, torch.zeros(3, 2, 3), gt_pts, torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 2, dtype=torch.bool), ROI)
    assert none.num == 0 and none.target.shape == (0, P, 2)
    no_gt = match_map(
        pts, torch.zeros(3, 2, 3), torch.zeros(3, 0, P, 2), torch.zeros(3, 0, dtype=torch.long), torch.zeros(3, 0, dtype=torch.bool), ROI
    )
    assert no_gt.num == 0


def test_more_gt_than_queries_matches_every_query():
    lines = torch.stack([_line(-20, y, 20, y) for y in (-9.0, -3.0, 3.0, 9.0)])
    pred = lines[[2, 0]]
    m = _match_one(pred, [0, 0], lines, [0, 0, 0, 0])
    assert m.num == 2
    assert sorted(zip(m.pred.tolist(), m.gt.tolist())) == [(0, 2), (1, 0)]


def test_wrong_point_count_is_a_contract_error():
    with pytest.raises(ContractError, match="map_points"):
        match_map(
            torch.zeros(1, 2, P, 2),
            torch.zeros(1, 2, 3),
            torch.zeros(1, 1, 10, 2),
            torch.zeros(1, 1, dtype=torch.long),
            torch.ones(1, 1, dtype=torch.bool),
            ROI,
        )


def test_points_cost_weight_is_configurable():
    """With no points cost, only the class decides, even against geometry."""
    a, b = _line(-20, -5, 20, -5), _line(-20, 6, 25, 8)
    pred = torch.stack([a, b])
    logits = _confident_logits([2, 0], 2)
    cfg = MatchConfig(cost_pts=0.0)
    m = match_map(pred[None], logits, torch.stack([a, b])[None], torch.tensor([[0, 2]]), torch.ones(1, 2, dtype=torch.bool), ROI, cfg)
    assert sorted(zip(m.pred.tolist(), m.gt.tolist())) == [(0, 1), (1, 0)]


def _real_sample_with_crossings():
    from uncad.data import real
    from uncad.data.samples import build_samples

    for path in real.list_real_scenes():
        samples, _ = build_samples(real.load_project_scene(path))
        for s in samples:
            cls = s.targets.map_cls
            ring = cls == int(MapClass.PED_CROSSING)
            if ring.sum() >= 2 and (~ring).sum() >= 4:
                return s
    raise AssertionError("no shipped real sample has 2 crossings and 4 lines")


def test_real_map_elements_are_recovered_from_reordered_noisy_copies():
    """Real GT (a shipped AV2/nuScenes sample): predictions are its elements in shuffled query
    slots, each reversed or cyclically shifted and jittered by 5 cm, between distractors."""
    s = _real_sample_with_crossings()
    gt = torch.from_numpy(s.targets.map_points)
    cls = torch.from_numpy(s.targets.map_cls)
    g = torch.Generator().manual_seed(0)
    m = len(gt)
    q = m + 5
    slots = torch.randperm(q, generator=g)[:m]
    pred = torch.rand(q, P, 2, generator=g) * torch.tensor([60.0, 30.0]) - torch.tensor([30.0, 15.0])
    expected = torch.empty(m, P, 2)
    for i in range(m):
        el = gt[i].flip(0) if i % 2 else gt[i]
        if cls[i] == int(MapClass.PED_CROSSING):
            el = el.roll(-(3 + i), 0)
        expected[i] = el
        pred[slots[i]] = el + 0.05 * torch.randn(P, 2, generator=g)
    logits = torch.full((1, q, 3), -4.0)
    logits[0, slots, cls] = 4.0
    match = match_map(pred[None], logits, gt[None], cls[None], torch.ones(1, m, dtype=torch.bool), ROI)
    assert match.num == m
    by_gt = dict(zip(match.gt.tolist(), range(m)))
    for i in range(m):
        k = by_gt[i]
        assert int(match.pred[k]) == int(slots[i])
        assert torch.allclose(match.target[k], expected[i])
