"""Detection metrics (uncad.metrics.detection): hand-built cases with answers known by construction,
the vectorised greedy matching against a plain loop, raster visibility, and GT-as-prediction on real-val."""

from __future__ import annotations

import numpy as np
import pytest

from uncad.errors import ContractError
from uncad.metrics.detection import DetectionConfig, detection_metrics, greedy_match, nuscenes_ap, visible_in_raster
from uncad.scene import AgentClass

V, P = int(AgentClass.VEHICLE), int(AgentClass.PEDESTRIAN)
GT = [np.array([[10.0, 0.0, 0.0, 4.0, 2.0], [0.0, 5.0, 0.0, 4.0, 2.0], [-10.0, -3.0, 0.0, 0.8, 0.8]])]
GT_CLS = [np.array([V, V, P])]
VISIBLE = [np.array([True, True, False])]  # the pedestrian is hidden


def _preds():
    """0.3 m off GT0 (vehicle 0.9), 1.5 m off GT1 (vehicle 0.8), 3 m off GT2 (pedestrian 0.7), a ghost
    (vehicle 0.6), and on GT2 exactly but below the score threshold (pedestrian 0.2)."""
    boxes = np.zeros((1, 5, 5))
    boxes[..., 3:] = 1.0
    boxes[0, :, :2] = [[10.3, 0.0], [0.0, 6.5], [-10.0, 0.0], [20.0, 10.0], [-10.0, -3.0]]
    scores = np.zeros((1, 5, len(AgentClass)))
    for a, (c, p) in enumerate([(V, 0.9), (V, 0.8), (P, 0.7), (V, 0.6), (P, 0.2)]):
        scores[0, a, c] = p
    return boxes, scores


def test_recall_precision_and_ap_of_a_hand_built_scene():
    r = detection_metrics(*_preds(), GT, GT_CLS, VISIBLE)
    assert r.recall_2m == 1.0  # both visible vehicles matched (0.3 m and 1.5 m)
    assert r.recall_2m_all == pytest.approx(2 / 3)  # the pedestrian's only prediction within 2 m scores 0.2 < 0.4
    assert r.precision_2m == 0.5 and (r.num_pred_kept, r.num_tp, r.num_gt, r.num_gt_visible) == (4, 2, 3, 2)
    # vehicle: at 0.5 / 1 m only the 0.9 detection hits (recall 0.5 at precision 1, then nothing): the
    # 40 of 90 recall bins in (0.1, 0.5] hold precision 1 -> AP 40/90; at 2 / 4 m both hit first: AP 1.
    assert [r.ap["vehicle"][t] for t in (0.5, 1.0, 2.0, 4.0)] == pytest.approx([40 / 90, 40 / 90, 1.0, 1.0])
    # pedestrian: FP (0.7, 3 m off) then TP (0.2): precision rises linearly 0 -> 0.5 over recall 0 -> 1,
    # AP = mean over r = 0.11..1 of max(r/2 - 0.1, 0) / 0.9 = 0.2; at 4 m the 0.7 detection hits first: AP 1.
    assert [r.ap["pedestrian"][t] for t in (0.5, 1.0, 2.0, 4.0)] == pytest.approx([0.2, 0.2, 0.2, 1.0])
    assert r.ap_class["vehicle"] == pytest.approx((2 * 40 / 90 + 2) / 4) and r.ap_class["pedestrian"] == pytest.approx(0.4)
    assert np.isnan(r.ap_class["cyclist"]) and r.mean_ap == pytest.approx(((2 * 40 / 90 + 2) / 4 + 0.4) / 2)  # classes without GT left out
    d = r.to_dict()
    assert d["unit"] == "fraction" and d["ap_class"]["cyclist"] is None
    assert d["num_gt_class"] == {"vehicle": 2, "pedestrian": 1, "cyclist": 0, "other": 0}


def test_score_threshold_is_the_selection_one_and_inclusive_counts_equality():
    vad, sd = DetectionConfig.for_family("vad"), DetectionConfig.for_family("sparsedrive")
    assert (vad.score_threshold, vad.score_inclusive, sd.score_threshold, sd.score_inclusive) == (0.4, False, 0.35, True)
    r = detection_metrics(*_preds(), GT, GT_CLS, VISIBLE, DetectionConfig(score_threshold=0.2, score_inclusive=True))
    assert (r.num_pred_kept, r.num_tp, r.recall_2m_all, r.precision_2m) == (5, 3, 1.0, 0.6)
    r = detection_metrics(*_preds(), GT, GT_CLS, VISIBLE, DetectionConfig(score_threshold=0.2, score_inclusive=False))
    assert r.num_pred_kept == 4
    assert detection_metrics(*_preds(), GT, GT_CLS, None).recall_2m == detection_metrics(*_preds(), GT, GT_CLS, None).recall_2m_all


def test_greedy_by_score_takes_the_gt_from_a_closer_lower_scored_prediction():
    gt_xy, gt_ok = np.array([[[0.0, 0.0]]]), np.ones((1, 1), bool)
    pred_xy = np.array([[[1.5, 0.0], [0.1, 0.0]]])
    m = greedy_match(pred_xy, np.array([[0.9, 0.5]]), np.ones((1, 2), bool), gt_xy, gt_ok, [1.0, 2.0])
    # at 1 m the high score misses and the closer, lower one matches; at 2 m the high score takes it first
    assert m[:, 0].tolist() == [[-1, 0], [0, -1]]


def _loop_match(xy, score, ok, gxy, gok, thr):
    out = np.full(score.shape, -1)
    for b in range(len(score)):
        taken = set()
        for a in sorted(np.flatnonzero(ok[b]), key=lambda a: (-score[b, a], a)):
            d = [np.linalg.norm(xy[b, a] - gxy[b, g]) if gok[b, g] and g not in taken else np.inf for g in range(gxy.shape[1])]
            if d and min(d) <= thr:
                out[b, a] = int(np.argmin(d))
                taken.add(out[b, a])
    return out


def test_vectorised_matching_equals_a_plain_loop_and_ignores_padding():
    rng = np.random.default_rng(0)
    xy, gxy = rng.uniform(-6, 6, (7, 9, 2)), rng.uniform(-6, 6, (7, 5, 2))
    score, ok, gok = rng.random((7, 9)), rng.random((7, 9)) < 0.8, rng.random((7, 5)) < 0.7
    got = greedy_match(xy, score, ok, gxy, gok, [0.5, 2.0, 4.0])
    for h, t in enumerate((0.5, 2.0, 4.0)):
        assert (got[h] == _loop_match(xy, score, ok, gxy, gok, t)).all()
    # metrics per sample group add up; padded (masked) predictions change nothing
    boxes = np.concatenate([xy, np.zeros((7, 9, 1)), np.ones((7, 9, 2))], -1)
    scores = np.zeros((7, 9, 4))
    scores[..., 0] = score
    gts = [np.concatenate([gxy[b, gok[b]], np.zeros((gok[b].sum(), 3)) + 1], 1) for b in range(7)]
    cls = [np.zeros(len(g), int) for g in gts]
    full = detection_metrics(boxes, scores, gts, cls, pred_mask=ok)
    pad = detection_metrics(
        np.concatenate([boxes, np.zeros((7, 3, 5))], 1),
        np.concatenate([scores, np.ones((7, 3, 4))], 1),
        gts,
        cls,
        pred_mask=np.concatenate([ok, np.zeros((7, 3), bool)], 1),
    )
    assert full.to_dict() == pad.to_dict()
    halves = [detection_metrics(boxes[s], scores[s], gts[s], cls[s], pred_mask=ok[s]) for s in (slice(0, 3), slice(3, 7))]
    assert full.num_tp == sum(h.num_tp for h in halves) and full.num_pred_kept == sum(h.num_pred_kept for h in halves)


def test_nuscenes_ap_edge_cases():
    assert np.isnan(nuscenes_ap(np.zeros(3), 0)) and nuscenes_ap(np.zeros(0), 4) == 0.0
    assert nuscenes_ap(np.ones(4), 4) == pytest.approx(1.0) and nuscenes_ap(np.zeros(5), 4) == 0.0
    assert nuscenes_ap(np.array([1, 1, 0, 0, 0]), 2) == pytest.approx(1.0)  # false positives after the last hit change nothing


def test_visibility_reads_the_current_occupancy_channel():
    from uncad.sim.perception import Channel, ego_to_raster

    raster = np.zeros((8, 120, 60), np.float32)
    boxes = np.array([[10.0, 2.0, 0.3, 4.0, 2.0], [-8.0, -4.0, 0.0, 4.0, 2.0], [5.0, 5.0, 0.0, 0.3, 0.3]])
    i, j = np.round(ego_to_raster(np.array([[10.5, 2.0], [5.0, 5.0]]))).astype(int).T
    raster[Channel.AGENTS_T0, i, j] = 1.0  # one pixel inside agent 0; the pixel holding agent 2 (smaller than a pixel)
    raster[Channel.AGENTS_T05, :, :] = 1.0  # the past does not make anyone visible now
    assert visible_in_raster(raster, boxes).tolist() == [True, False, True]
    assert visible_in_raster(raster, np.zeros((0, 5))).shape == (0,)
    with pytest.raises(ContractError, match="raster"):
        visible_in_raster(np.zeros((3, 4, 4)), boxes)


def test_bad_inputs_are_one_line_errors():
    boxes, scores = _preds()
    with pytest.raises(ContractError, match=r"pred_scores \[B, A, 4\]"):
        detection_metrics(boxes, scores[..., :3], GT, GT_CLS)
    with pytest.raises(ContractError, match="probabilities"):
        detection_metrics(boxes, scores * 3, GT, GT_CLS)
    with pytest.raises(ContractError, match="expected 1 GT entries"):
        detection_metrics(boxes, scores, GT * 2, GT_CLS * 2)
    with pytest.raises(ContractError, match="gt_cls"):
        detection_metrics(boxes, scores, GT, [np.array([V])])
    with pytest.raises(ContractError, match="finite"):
        detection_metrics(boxes * np.nan, scores, GT, GT_CLS)


def test_ground_truth_as_predictions_on_real_val_is_perfect():
    from uncad.data.sources import load_data
    from uncad.metrics.detection import gt_visibility

    samples = load_data("real-val", limit=20)
    gts = [s.targets.agent_boxes for s in samples]
    a = max(len(g) for g in gts)
    boxes = np.zeros((len(samples), a, 5))
    scores = np.zeros((len(samples), a, len(AgentClass)))
    mask = np.zeros((len(samples), a), bool)
    for b, s in enumerate(samples):
        n = len(gts[b])
        boxes[b, :n], mask[b, :n] = gts[b], True
        scores[b, np.arange(n), s.targets.agent_cls] = 1.0
    visible = gt_visibility(samples)
    r = detection_metrics(boxes, scores, gts, [s.targets.agent_cls for s in samples], visible, pred_mask=mask)
    assert r.recall_2m == r.recall_2m_all == r.precision_2m == 1.0 and r.mean_ap == pytest.approx(1.0)
    # occlusion hides some agents of these logs, and most are seen
    assert 0.3 * r.num_gt < r.num_gt_visible < r.num_gt
