"""Vectorised-map detection AP by Chamfer distance (the MapTR / VAD convention).

Per sample, predictions are ``M`` polylines of ``P`` points with class scores; ground truth is
``G`` polylines with classes (ego frame, metres). Following MapTR's evaluation:

1. detections: the top ``max_detections`` (query, class) pairs of each sample by score, so one
   query may be a detection of several classes;
2. every polyline is densified to ``num_eval_points`` points evenly spaced by arc length;
3. Chamfer distance ``CD(a, b) = (mean_i min_j |a_i - b_j| + mean_j min_i |a_i - b_j|) / 2``;
   it ignores point order, so the ambiguous order of GT elements does not matter;
4. per class and threshold, detections of all samples are sorted by score; each is a true
   positive when its closest GT of that class and sample (smallest CD) lies within the threshold
   and was not taken by a higher-scored detection, else a false positive;
5. AP is the area under the precision envelope (VOC "area" mode); the reported value per class
   is the mean over thresholds 0.5 / 1.0 / 1.5 m and mAP the mean over classes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import ContractError
from ..scene import MapClass
from .results import RATE, json_float


@dataclass(frozen=True)
class MapAPConfig:
    """thresholds: Chamfer thresholds in metres; num_eval_points: densified points per polyline;
    max_detections: (query, class) detections kept per sample."""

    thresholds: tuple = (0.5, 1.0, 1.5)
    num_eval_points: int = 100
    max_detections: int = 50
    num_classes: int = len(MapClass)


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def densify(lines: np.ndarray, num: int) -> np.ndarray:
    """Resample polylines ``[..., P, 2]`` to ``[..., num, 2]`` evenly by arc length (vectorised).

    Zero-length polylines become ``num`` copies of their first point.
    """
    p = np.asarray(lines, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=-2), axis=-1)  # [..., P-1]
    cum = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, -1)], -1)  # [..., P]
    total = cum[..., -1:]
    s = np.linspace(0.0, 1.0, num) * total  # [..., num]
    idx = np.clip((cum[..., None, :] <= s[..., :, None]).sum(-1) - 1, 0, p.shape[-2] - 2)  # segment per sample point
    c0 = np.take_along_axis(cum, idx, -1)
    ln = np.take_along_axis(seg, idx, -1)
    w = np.where(ln > 1e-12, (s - c0) / np.maximum(ln, 1e-12), 0.0)[..., None]
    a = np.take_along_axis(p, idx[..., None], -2)
    b = np.take_along_axis(p, idx[..., None] + 1, -2)
    return a + w * (b - a)


def chamfer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Chamfer distance ``[A]`` between paired polylines ``a [A, Q, 2]`` and ``b [A, Q', 2]``.

    Squared distances come from a batched matrix product (``|a|^2 + |b|^2 - 2 a.b``), which
    avoids an ``[A, Q, Q', 2]`` difference tensor; the root is taken after the minimum.
    """
    d2 = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2.0 * np.einsum("aqd,ard->aqr", a, b)
    np.maximum(d2, 0.0, out=d2)
    return (np.sqrt(d2.min(-1)).mean(-1) + np.sqrt(d2.min(-2)).mean(-1)) / 2.0


def average_precision(tp: np.ndarray, num_gt: int) -> float:
    """VOC area-mode AP of detections already sorted by descending score (``tp`` 0/1)."""
    if num_gt == 0:
        return float("nan")
    tp = np.asarray(tp, dtype=np.float64)
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    recall = np.concatenate([[0.0], ctp / num_gt, [1.0]])
    precision = np.concatenate([[0.0], ctp / np.maximum(ctp + cfp, 1e-12), [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # the precision envelope
    step = np.flatnonzero(recall[1:] != recall[:-1])
    return float(((recall[step + 1] - recall[step]) * precision[step + 1]).sum())


@dataclass(frozen=True)
class MapAPResult:
    """ap[c][thr] per class and threshold, ap_class[c] (mean over thresholds), mean_ap."""

    ap: dict
    ap_class: dict
    mean_ap: float
    num_gt: dict

    def to_dict(self) -> dict:
        return {
            "unit": RATE,  # every AP is a fraction (0-1)
            "ap": {c: {str(t): json_float(v) for t, v in d.items()} for c, d in self.ap.items()},
            "ap_class": {c: json_float(v) for c, v in self.ap_class.items()},
            "mean_ap": json_float(self.mean_ap),
            "num_gt": dict(self.num_gt),
        }


def _bbox_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between axis-aligned bounding boxes ``[..., 4]`` (xmin, ymin, xmax, ymax); 0 if they overlap."""
    gx = np.maximum(0.0, np.maximum(a[..., 0] - b[..., 2], b[..., 0] - a[..., 2]))
    gy = np.maximum(0.0, np.maximum(a[..., 1] - b[..., 3], b[..., 1] - a[..., 3]))
    return np.hypot(gx, gy)


# long: the vectorised matching (detections, GT groups, candidate pairs, closest GT) and the AP per class and threshold share its arrays
def map_ap(
    pred_points: Any,
    pred_scores: Any,
    gt_points: Sequence[np.ndarray],
    gt_cls: Sequence[np.ndarray],
    config: MapAPConfig = MapAPConfig(),
    pred_mask: Any = None,
) -> MapAPResult:
    """Chamfer AP of map predictions over a set of samples.

    pred_points [B, M, P, 2] metres; pred_scores [B, M, C] class probabilities in [0, 1]
    (e.g. ``MapPrediction.scores``); pred_mask [B, M] bool or None (all real);
    gt_points: B arrays ``[G_b, P', 2]``; gt_cls: B arrays ``[G_b]`` of :class:`MapClass`.

    Chamfer distances are computed only for (detection, GT) pairs of the same sample and class
    whose bounding boxes lie within the largest threshold: every point of a pair farther apart
    is farther than that, so such a pair can neither match nor be a detection's closest
    matchable GT. Because each detection claims one fixed GT (its closest), the greedy matching
    reduces to "the highest-scored claimant of each GT is the true positive", done by sorting.
    """
    pts, scores = _np(pred_points).astype(np.float64), _np(pred_scores).astype(np.float64)
    nc = config.num_classes
    if pts.ndim != 4 or pts.shape[-1] != 2 or scores.shape != pts.shape[:2] + (nc,):
        raise ContractError(f"map_ap: expected pred_points [B, M, P, 2] and pred_scores [B, M, {nc}], got {pts.shape} and {scores.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(scores).all()):
        raise ContractError("map_ap: pred_points/pred_scores: expected finite values, got NaN or inf")
    b, m = pts.shape[:2]
    if len(gt_points) != b or len(gt_cls) != b:
        raise ContractError(f"map_ap: expected {b} GT entries, got {len(gt_points)} points and {len(gt_cls)} classes")
    mask = np.ones((b, m), bool) if pred_mask is None else _np(pred_mask).astype(bool)

    # Detections: top-k (query, class) pairs per sample, flattened over the batch.
    flat = np.where(mask[..., None], scores, -np.inf).reshape(b, -1)
    k = min(config.max_detections, flat.shape[1])
    top = np.argsort(-flat, axis=1, kind="stable")[:, :k]
    top_score = np.take_along_axis(flat, top, 1)
    keep = np.isfinite(top_score)
    d_sample = np.broadcast_to(np.arange(b)[:, None], top.shape)[keep]
    d_query, d_cls = np.divmod(top[keep], nc)
    d_score = top_score[keep]
    d_pts = densify(pts[d_sample, d_query], config.num_eval_points)  # [D, Q, 2]

    # GT flattened over the batch, sorted by (sample, class) so each group is contiguous.
    g_sample = np.concatenate([np.full(len(c), i) for i, c in enumerate(gt_cls)]).astype(np.int64)
    g_cls = np.concatenate([np.asarray(c, np.int64) for c in gt_cls]) if b else np.zeros(0, np.int64)
    g_raw = [np.asarray(g, np.float64).reshape(-1, *np.shape(g)[1:]) for g in gt_points if len(g)]
    g_pts = densify(np.concatenate(g_raw), config.num_eval_points) if g_raw else np.zeros((0, config.num_eval_points, 2))
    group = g_sample * nc + g_cls
    order = np.argsort(group, kind="stable")
    g_pts, group, g_cls = g_pts[order], group[order], g_cls[order]
    num_gt = np.bincount(g_cls, minlength=nc)

    # Candidate pairs: each detection against the GT of its (sample, class) group, pruned by bbox gap.
    d_group = d_sample * nc + d_cls
    start = np.searchsorted(group, d_group, "left")
    count = np.searchsorted(group, d_group, "right") - start
    pair_det = np.repeat(np.arange(len(d_group)), count)
    pair_gt = np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())
    box = lambda x: np.concatenate([x.min(1), x.max(1)], -1)  # noqa: E731 - [N, 4]
    near = _bbox_gap(box(d_pts)[pair_det], box(g_pts)[pair_gt]) <= max(config.thresholds)
    pair_det, pair_gt = pair_det[near], pair_gt[near]
    cd = np.concatenate(
        [chamfer(d_pts[pair_det[i : i + 512]], g_pts[pair_gt[i : i + 512]]) for i in range(0, len(pair_det), 512)] or [np.zeros(0)]
    )

    # Each detection's closest candidate GT (or none).
    best_cd = np.full(len(d_group), np.inf)
    best_gt = np.full(len(d_group), -1)
    if len(cd):
        by = np.lexsort((cd, pair_det))  # per detection, ascending CD
        first = np.r_[True, pair_det[by][1:] != pair_det[by][:-1]]
        best_cd[pair_det[by][first]] = cd[by][first]
        best_gt[pair_det[by][first]] = pair_gt[by][first]

    names = [MapClass(c).name.lower() for c in range(nc)]
    ap, ap_class = {}, {}
    for c in range(nc):
        sel = np.flatnonzero(d_cls == c)
        sel = sel[np.argsort(-d_score[sel], kind="stable")]
        ap[names[c]] = {}
        for thr in config.thresholds:
            claims = best_cd[sel] <= thr
            tp = np.zeros(len(sel))
            claimed = np.flatnonzero(claims)
            _, first_claim = np.unique(best_gt[sel][claimed], return_index=True)
            tp[claimed[first_claim]] = 1.0
            ap[names[c]][thr] = average_precision(tp, int(num_gt[c]))
        ap_class[names[c]] = float(np.mean(list(ap[names[c]].values())))
    finite = [v for v in ap_class.values() if np.isfinite(v)]
    return MapAPResult(ap, ap_class, float(np.mean(finite)) if finite else float("nan"), {names[c]: int(num_gt[c]) for c in range(nc)})
