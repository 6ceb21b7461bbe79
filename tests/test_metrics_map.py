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
    assert chamfer(a, b)[0] == pytest.approx(0.7)
    assert chamfer(a, densify(line(0)[::-1][None].copy(), 100))[0] == pytest.approx(0.0, abs=1e-6)
    # Against the definition, on random polylines of different lengths.
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 5, (3, 7, 2)), rng.normal(0, 5, (3, 11, 2))
    want = [
        (np.mean([min(np.linalg.norm(p - q) for q in yy) for p in xx]) + np.mean([min(np.linalg.norm(p - q) for p in xx) for q in yy])) / 2
        for xx, yy in zip(x, y)
    ]
    np.testing.assert_allclose(chamfer(x, y), want)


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
    pred = MapPrediction(
        points=torch.tensor(gp[0][None], dtype=torch.float32), logits=torch.full((1, 3, 3), -5.0) + 10 * torch.eye(3)[None]
    )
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
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing matched: an empty plot, without matplotlib's empty-legend warning
        assert plot_reliability(calibration(far), tmp_path / "empty.png").stat().st_size > 1000
    with pytest.raises(ContractError, match="positive Laplace scales"):
        match_points(pred, -scale, scores, gt, [np.array([0])])


def _brute_force_ap(pts, scores, gts, gcls, cfg=MapAPConfig()):
    """MapTR's procedure written the obvious way: full CD matrices, greedy loop per sample."""
    dets = {c: [] for c in range(3)}  # (score, tp per threshold)
    num_gt = np.zeros(3, int)
    for i in range(len(pts)):
        flat = scores[i].reshape(-1)
        top = np.argsort(-flat, kind="stable")[: cfg.max_detections]
        g_dense = densify(gts[i], cfg.num_eval_points)
        for c in range(3):
            num_gt[c] += int((gcls[i] == c).sum())
            q = [t // 3 for t in top if t % 3 == c]
            gsel = np.flatnonzero(gcls[i] == c)
            cd = np.array(
                [[chamfer(densify(pts[i, qq][None], cfg.num_eval_points), g_dense[g][None])[0] for g in gsel] for qq in q]
            ).reshape(len(q), len(gsel))
            for thr_i, thr in enumerate(cfg.thresholds):
                covered = set()
                for r in np.argsort(-scores[i, q, c], kind="stable"):
                    ok = len(gsel) and cd[r].min() <= thr and int(cd[r].argmin()) not in covered
                    if ok:
                        covered.add(int(cd[r].argmin()))
                    dets[c].append((scores[i, q[r], c], thr_i, float(ok)))
    out = {}
    for c in range(3):
        for thr_i, thr in enumerate(cfg.thresholds):
            rows = sorted([d for d in dets[c] if d[1] == thr_i], key=lambda d: -d[0])
            out[(c, thr)] = average_precision(np.array([d[2] for d in rows]), num_gt[c])
    return out


def test_vectorised_ap_equals_the_straightforward_procedure():
    rng = np.random.default_rng(4)
    b, m = 6, 12
    gts, gcls, pts = [], [], np.zeros((b, m, P, 2))
    for i in range(b):
        g = rng.integers(2, 6)
        start, d = rng.uniform(-20, 20, (g, 1, 2)), rng.normal(0, 1, (g, 1, 2))
        gts.append(start + np.linspace(0, 8, P)[None, :, None] * d)
        gcls.append(rng.integers(0, 3, g))
        for j in range(m):  # noisy copies of GT elements (some twice) and junk
            pts[i, j] = (
                gts[i][j % g] + rng.normal(0, rng.choice([0.1, 0.6, 1.2, 5.0]), (1, 2)) if j < 2 * g else rng.uniform(-25, 25, (P, 2))
            )
    scores = rng.random((b, m, 3))
    got = map_ap(pts, scores, gts, gcls, MapAPConfig(max_detections=20))
    want = _brute_force_ap(pts, scores, gts, gcls, MapAPConfig(max_detections=20))
    names = ("divider", "ped_crossing", "boundary")
    for (c, thr), v in want.items():
        assert got.ap[names[c]][thr] == pytest.approx(v), (names[c], thr)
    assert 0 < got.mean_ap < 1


def test_real_split_maps_scored_against_themselves():
    """On the shipped real validation logs: the GT map as a prediction scores AP 1; the same map
    shifted 2 m sideways scores 0 at 0.5 m, and its elements stay matched for calibration."""
    from uncad.data.splits import load_samples

    samples, _ = load_samples("real-val")
    samples = samples[::5]
    m = max(len(s.targets.map_cls) for s in samples)
    pts = np.zeros((len(samples), m, P, 2))
    scores = np.zeros((len(samples), m, 3))
    mask = np.zeros((len(samples), m), bool)
    for i, s in enumerate(samples):
        g = len(s.targets.map_cls)
        pts[i, :g] = s.targets.map_points
        scores[i, np.arange(g), s.targets.map_cls] = 0.9
        mask[i, :g] = True
    gts, gcls = [s.targets.map_points for s in samples], [s.targets.map_cls for s in samples]
    assert sum(len(c) for c in gcls) > 50
    perfect = map_ap(pts, scores, gts, gcls, pred_mask=mask)
    assert perfect.mean_ap == pytest.approx(1.0)
    shifted = map_ap(pts + [0.0, 2.0], scores, gts, gcls, pred_mask=mask)
    assert all(shifted.ap[c][0.5] < 0.2 for c in shifted.ap if perfect.num_gt[c])
    matched = match_points(pts, np.full(pts.shape, 0.5), np.where(mask[..., None], scores, 0.0), gts, gcls)
    assert len(matched.err) == sum(len(c) for c in gcls) * P and np.abs(matched.err).max() < 1e-5
