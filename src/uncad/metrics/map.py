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
    """Symmetric Chamfer distance ``[A, B]`` between polylines ``a [A, Q, 2]`` and ``b [B, Q, 2]``."""
    if not len(a) or not len(b):
        return np.zeros((len(a), len(b)))
    d = np.linalg.norm(a[:, None, :, None, :] - b[None, :, None, :, :], axis=-1)  # [A, B, Q, Q]
    return (d.min(-1).mean(-1) + d.min(-2).mean(-1)) / 2.0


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
        f = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731 - JSON has no NaN
        return {
            "ap": {c: {str(t): f(v) for t, v in d.items()} for c, d in self.ap.items()},
            "ap_class": {c: f(v) for c, v in self.ap_class.items()},
            "mean_ap": f(self.mean_ap),
            "num_gt": dict(self.num_gt),
        }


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
    """
    pts, scores = _np(pred_points).astype(np.float64), _np(pred_scores).astype(np.float64)
    b, m = pts.shape[:2]
    if pts.ndim != 4 or pts.shape[-1] != 2 or scores.shape != (b, m, config.num_classes):
        raise ContractError(f"map_ap: expected pred_points [B, M, P, 2] and pred_scores [B, M, {config.num_classes}], got {pts.shape} and {scores.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(scores).all()):
        raise ContractError("map_ap: pred_points/pred_scores: expected finite values, got NaN or inf")
    if len(gt_points) != b or len(gt_cls) != b:
        raise ContractError(f"map_ap: expected {b} GT entries, got {len(gt_points)} points and {len(gt_cls)} classes")
    mask = np.ones((b, m), bool) if pred_mask is None else _np(pred_mask).astype(bool)
    flat = np.where(mask[..., None], scores, -np.inf).reshape(b, -1)
    k = min(config.max_detections, flat.shape[1])
    top = np.argsort(-flat, axis=1, kind="stable")[:, :k]  # [B, k] (query * C + class)
    dense_pred = densify(pts, config.num_eval_points)  # [B, M, Q, 2]
    names = [MapClass(c).name.lower() for c in range(config.num_classes)]
    # Per class: (score, sample, CD to each GT of that sample) for every detection.
    det_scores = {c: [] for c in range(config.num_classes)}
    det_cd = {c: [] for c in range(config.num_classes)}
    det_sample = {c: [] for c in range(config.num_classes)}
    num_gt = {c: 0 for c in range(config.num_classes)}
    for i in range(b):  # per sample: gather its detections, CD against its GT, all vectorised
        g_cls = np.asarray(gt_cls[i], dtype=np.int64)
        g_pts = densify(np.asarray(gt_points[i], dtype=np.float64), config.num_eval_points) if len(g_cls) else np.zeros((0, config.num_eval_points, 2))
        q, c = np.divmod(top[i], config.num_classes)
        ok = np.isfinite(flat[i, top[i]])
        q, c = q[ok], c[ok]
        for cl in range(config.num_classes):
            sel = c == cl
            gsel = g_cls == cl
            num_gt[cl] += int(gsel.sum())
            if sel.any():
                det_scores[cl].append(scores[i, q[sel], cl])
                det_cd[cl].append(chamfer(dense_pred[i, q[sel]], g_pts[gsel]))
                det_sample[cl].append(np.full(int(sel.sum()), i))
    ap, ap_class = {}, {}
    for cl in range(config.num_classes):
        name = names[cl]
        ap[name] = {}
        s = np.concatenate(det_scores[cl]) if det_scores[cl] else np.zeros(0)
        samples = np.concatenate(det_sample[cl]) if det_sample[cl] else np.zeros(0, np.int64)
        rows = [row for arr in det_cd[cl] for row in arr]  # CD of each detection to its sample's GT
        order = np.argsort(-s, kind="stable")
        nearest = [(int(np.argmin(rows[d])), float(np.min(rows[d]))) if len(rows[d]) else (-1, np.inf) for d in order]
        for thr in config.thresholds:
            tp = np.zeros(len(s))
            taken: set = set()
            # Greedy in global score order (MapTR): a detection claims its closest GT; if a
            # higher-scored detection already claimed it, it is a false positive.
            for rank, (d, (j, cd)) in enumerate(zip(order, nearest)):
                if cd <= thr and (samples[d], j) not in taken:
                    taken.add((samples[d], j))
                    tp[rank] = 1.0
            ap[name][thr] = average_precision(tp, num_gt[cl])
        ap_class[name] = float(np.mean(list(ap[name].values())))
    finite = [v for v in ap_class.values() if np.isfinite(v)]
    return MapAPResult(ap, ap_class, float(np.mean(finite)) if finite else float("nan"), {names[c]: n for c, n in num_gt.items()})
