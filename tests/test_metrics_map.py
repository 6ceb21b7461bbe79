"""Map AP and calibration on hand-built maps whose answers follow from their construction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.errors import ContractError
from uncad.metrics.calibration import CalibrationConfig, calibration, equivalent_orders, match_points, plot_reliability
from uncad.metrics.map import MapAPConfig, average_precision, chamfer, densify, map_ap
from uncad.predictions import MapPrediction

P = 20


def line(y, x0=0.0, x1=10.0):
    return np.stack([np.linspace(x0, x1, P), np.full(P, float(y))], -1)


def gt_map():
    pts = np.stack([line(0), line(4), line(8)])
    return [pts], [np.array([0, 1, 2])]


def test_chamfer_of_parallel_lines_is_their_offset_and_ignores_order():
    a, b = densify(line(0)[None], 100), densify(line(0.7)[None], 100)
    assert chamfer(a, b)[0, 0] == pytest.approx(0.7)
    assert chamfer(a, densify(line(0)[::-1][None].copy(), 100))[0, 0] == pytest.approx(0.0, abs=1e-9)


def test_perfect_map_has_ap_one_and_offsets_cross_the_thresholds():
    gp, gc = gt_map()
    scores = np.eye(3)[None] * 0.9
    assert map_ap(gp[0][None], scores, gp, gc).mean_ap == pytest.approx(1.0)
    # Shifted by 0.8 m: a miss at 0.5 m, a hit at 1.0 and 1.5 m -> per-class AP 2/3.
    res = map_ap((gp[0] + [0, 0.8])[None], scores, gp, gc)
    for name in ("divider", "ped_crossing", "boundary"):
        assert res.ap[name] == {0.5: 0.0, 1.0: 1.0, 1.5: 1.0}
        assert res.ap_class[name] == pytest.approx(2 / 3)


def test_duplicate_detection_is_a_false_positive_and_ranking_matters():
    gp, gc = [line(0)[None]], [np.array([0])]
    # Two detections of the same divider: the higher-scored one is the TP, the other an FP.
    pts = np.stack([line(0.1), line(0.2)])[None]
    scores = np.array([[[0.9, 0, 0], [0.8, 0, 0]]])
    assert map_ap(pts, scores, gp, gc).ap["divider"][0.5] == pytest.approx(1.0)  # FP after full recall
    scores_swapped = np.array([[[0.3, 0, 0], [0.8, 0, 0]]])
    far = np.stack([line(0.1), line(3.0)])[None]  # the higher-scored detection is wrong
    assert map_ap(far, scores_swapped, gp, gc).ap["divider"][0.5] == pytest.approx(0.5)


def test_average_precision_area_mode():
    assert average_precision(np.array([1, 0, 1]), 2) == pytest.approx(1 * 0.5 + 2 / 3 * 0.5)
    assert np.isnan(average_precision(np.array([]), 0))


def test_map_ap_accepts_torch_map_prediction_and_rejects_nan():
    gp, gc = gt_map()
    pred = MapPrediction(points=torch.tensor(gp[0][None], dtype=torch.float32), logits=torch.full((1, 3, 3), -5.0) + 10 * torch.eye(3)[None])
    assert map_ap(pred.points, pred.scores, gp, gc).mean_ap == pytest.approx(1.0)
    bad = gp[0][None].copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ContractError, match="expected finite"):
        map_ap(bad, np.ones((1, 3, 3)), gp, gc)


def test_equivalent_orders_of_a_closed_outline():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], float)
    orders = equivalent_orders(sq, closed=True)
    assert orders.shape == (8, 5, 2)
    assert all(np.allclose(o[0], o[-1]) for o in orders)
    assert equivalent_orders(sq[:4], closed=False).shape == (2, 4, 2)


def test_calibration_of_a_laplace_head_that_is_calibrated_by_construction():
    rng = np.random.default_rng(0)
    b_true = rng.uniform(0.05, 0.6, (1, 40, P, 2))
    gt = np.stack([line(y) for y in np.arange(40) * 2.0])  # 40 dividers 2 m apart
    pred = gt[None] + rng.laplace(0.0, b_true)  # errors drawn from the predicted Laplace
    scores = np.zeros((1, 40, 3))
    scores[..., 0] = 0.9
    # Reverse half of the GT point orders: matching must find the equivalent order.
    gt_rev = gt.copy()
    gt_rev[::2] = gt_rev[::2, ::-1]
    m = match_points(pred, b_true, scores, [gt_rev], [np.zeros(40, np.int64)])
    assert len(m.err) == 40 * P
    res = calibration(m)
    for k in (1.0, 2.0, 3.0):
        emp, nominal = res.coverage["divider"][k]
        assert emp == pytest.approx(nominal, abs=0.03)
    assert res.nll["divider"] == pytest.approx(np.mean(np.log(2 * b_true) + 1.0), abs=0.05)
    for lo, hi, mb, me, n in res.reliability:  # E|e| = b in every bin
        assert me == pytest.approx(mb, rel=0.25)
    over = calibration(match_points(pred, b_true * 4, scores, [gt], [np.zeros(40, np.int64)]))
    assert over.coverage["divider"][1.0][0] > 0.9  # overestimated b: over-covers


def test_calibration_ignores_low_scores_and_far_matches(tmp_path):
    gt = [line(0)[None]]
    pred = np.stack([line(0.1), line(5.0)])[None]
    scale = np.full(pred.shape, 0.2)
    scores = np.array([[[0.9, 0, 0], [0.1, 0, 0]]])
    m = match_points(pred, scale, scores, gt, [np.array([0])])
    assert len(m.err) == P and np.allclose(m.err[:, 1], -0.1)
    far = match_points(pred[:, 1:], scale[:, 1:], np.array([[[0.9, 0, 0]]]), gt, [np.array([0])], CalibrationConfig(max_match_distance=1.0))
    assert len(far.err) == 0
    assert plot_reliability(calibration(m), tmp_path / "rel.png").stat().st_size > 1000
    with pytest.raises(ContractError, match="positive Laplace scales"):
        match_points(pred, -scale, scores, gt, [np.array([0])])
