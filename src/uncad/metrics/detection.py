"""Agent detection metrics by centre distance (pure numpy): recall, precision and nuScenes-style AP.

Inputs per evaluated set of ``B`` samples (ego frame, metres):

* predictions: ``boxes [B, A, 5]`` (x, y, yaw, length, width), ``scores [B, A, C]`` class
  probabilities in ``[0, 1]`` (e.g. ``AgentPrediction.logits.sigmoid()``, :class:`AgentClass`
  order), optional ``mask [B, A]`` (False = padding);
* ground truth: ``B`` arrays of boxes ``[G_b, 5]`` and classes ``[G_b]``, and optionally a
  ``visible [G_b]`` bool per GT agent (:func:`visible_in_raster`).

Definitions (``docs/metrics.md`` writes them out):

* a prediction's *detection score* is its best class probability (as UCAS's agent check);
* **matching** (greedy by score): per sample, predictions in descending score order each take
  the closest still-unmatched GT centre; a match needs centre distance ``<= threshold``;
* ``recall_2m`` / ``recall_2m_all`` / ``precision_2m``: class-agnostic matching at 2 m of the
  predictions whose detection score passes the planner's own selection agent threshold (``> 0.4``
  for VAD, ``>= 0.5`` for the SparseDrive planners, whose authors' preset is ``>= 0.35``;
  :mod:`uncad.selection`); recall = matched GT / GT
  (visible GT only, or every GT in the ROI), precision = matched predictions / kept predictions
  (:func:`threshold_match`; the motion metrics of :mod:`uncad.metrics.motion` score the same matches);
* ``mean_ap``: per class, every prediction labelled with its arg-max class and scored by that
  class's probability, matched to GT of the same class (greedy by score over all samples, as
  nuScenes); precision (at each distinct recall, the value when it was first reached) is
  interpolated at 101 recall points and
  ``AP = mean(max(p - min_precision, 0) for recall > min_recall) / (1 - min_precision)``
  (nuScenes' ``calc_ap``, 0.1 / 0.1); averaged over the thresholds 0.5 / 1 / 2 / 4 m per class,
  and over classes that have GT for ``mean_ap``.

All values are fractions in ``[0, 1]``; ``None`` in :meth:`DetectionResult.to_dict` where a
denominator is zero (no GT of a class, no kept prediction).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np

from ..errors import ContractError
from ..scene import AgentClass
from ..sim.perception import Channel, PerceptionConfig, ego_to_raster, raster_to_ego
from .results import RATE, json_float


@dataclass(frozen=True)
class DetectionConfig:
    """``match_distance``: centre distance (m) of recall/precision; ``score_threshold`` and
    ``score_inclusive``: which predictions count there (``score >= t`` if inclusive, else
    ``> t``); ``ap_thresholds``: centre distances (m) of AP; ``min_recall`` / ``min_precision``:
    nuScenes' AP clipping; ``num_classes``: length of the class axis."""

    match_distance: float = 2.0
    score_threshold: float = 0.4
    score_inclusive: bool = False
    ap_thresholds: tuple = (0.5, 1.0, 2.0, 4.0)
    min_recall: float = 0.1
    min_precision: float = 0.1
    num_classes: int = len(AgentClass)

    def __post_init__(self) -> None:
        if not (self.match_distance > 0 and all(t > 0 for t in self.ap_thresholds) and self.ap_thresholds):
            raise ContractError(f"DetectionConfig: expected positive distances, got {self.match_distance} and {self.ap_thresholds}")
        if not (0 <= self.min_recall < 1 and 0 <= self.min_precision < 1):
            raise ContractError(
                f"DetectionConfig: expected min_recall/min_precision in [0, 1), " f"got {self.min_recall}, {self.min_precision}"
            )

    @classmethod
    def for_family(cls, family: str, **overrides) -> "DetectionConfig":
        """The agent score threshold of the family's *reference* UCAS preset (VAD ``> 0.4``,
        SparseDrive ``>= 0.35``). The evaluating commands score at the planner's own selection
        threshold instead (:func:`uncad.scoring.score`; SparseDrive planners ``>= 0.5``)."""
        from ..select import UCASConfig

        u = UCASConfig.sparsedrive() if family == "sparsedrive" else UCASConfig.vad()
        return cls(**{"score_threshold": u.agent_score_min, "score_inclusive": u.agent_score_inclusive, **overrides})


@dataclass(frozen=True)
class DetectionResult:
    """Scalar metrics (fractions) plus the counts behind them; ``ap[c][thr]`` and ``ap_class[c]``."""

    recall_2m: float
    recall_2m_all: float
    precision_2m: float
    mean_ap: float
    ap: dict
    ap_class: dict
    num_gt: int
    num_gt_visible: int
    num_gt_class: dict
    num_pred_kept: int
    num_tp: int
    config: DetectionConfig

    def to_dict(self) -> dict:
        c = self.config
        return {
            "unit": RATE,
            "recall_2m": json_float(self.recall_2m),
            "recall_2m_all": json_float(self.recall_2m_all),
            "precision_2m": json_float(self.precision_2m),
            "mean_ap": json_float(self.mean_ap),
            "ap_class": {k: json_float(v) for k, v in self.ap_class.items()},
            "ap": {k: {str(t): json_float(v) for t, v in d.items()} for k, d in self.ap.items()},
            "num_gt": self.num_gt,
            "num_gt_visible": self.num_gt_visible,
            "num_gt_class": dict(self.num_gt_class),
            "num_pred_kept": self.num_pred_kept,
            "num_tp": self.num_tp,
            "match_distance_m": c.match_distance,
            "score_threshold": c.score_threshold,
            "score_inclusive": c.score_inclusive,
            "ap_thresholds_m": list(c.ap_thresholds),
        }


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def visible_in_raster(raster: np.ndarray, boxes: np.ndarray, threshold: float = 0.5, perception: Any = None) -> np.ndarray:
    """``[G]`` bool: GT agent ``boxes [G, 5]`` (ego frame) that show in the raster's current
    occupancy channel ``Channel.AGENTS_T0`` of ``raster [C, H, W]``.

    An agent is visible when any of its pixels has occupancy ``> threshold``; its pixels are those
    whose centres lie inside its box, plus the pixel holding its centre (so an agent smaller than
    a pixel still has one). Agents the sensor missed or that lie in another agent's occlusion
    shadow are not drawn in that channel (:func:`uncad.sim.perception.render_layers`).
    """
    cfg = perception or PerceptionConfig()
    r = np.asarray(raster)
    b = np.asarray(boxes, np.float64).reshape(-1, 5)
    if r.ndim != 3 or r.shape[0] <= int(Channel.AGENTS_T0):
        raise ContractError(f"visible_in_raster: expected raster [C > {int(Channel.AGENTS_T0)}, H, W], got {r.shape}")
    occ = r[int(Channel.AGENTS_T0)] > threshold  # [H, W]
    h, w = occ.shape
    if not len(b):
        return np.zeros(0, bool)
    centres = raster_to_ego(np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1), cfg).reshape(-1, 2)  # [HW, 2]
    d = centres[None] - b[:, None, :2]  # [G, HW, 2]
    c, s = np.cos(b[:, 2])[:, None], np.sin(b[:, 2])[:, None]
    along, across = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    inside = (np.abs(along) <= b[:, 3:4] / 2) & (np.abs(across) <= b[:, 4:5] / 2)  # [G, HW]
    vis = (inside & occ.reshape(1, -1)).any(1)
    ij = np.round(ego_to_raster(b[:, :2], cfg)).astype(int)
    on = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
    vis[on] |= occ[ij[on, 0], ij[on, 1]]
    return vis


def greedy_match(
    pred_xy: np.ndarray,
    pred_score: np.ndarray,
    pred_valid: np.ndarray,
    gt_xy: np.ndarray,
    gt_valid: np.ndarray,
    thresholds: Sequence[float],
) -> np.ndarray:
    """Greedy-by-score centre matching per sample, for several thresholds at once.

    pred_xy [B, A, 2], pred_score [B, A], pred_valid [B, A] bool; gt_xy [B, G, 2], gt_valid [B, G]
    bool; thresholds [H] metres. Returns ``[H, B, A]`` int: the GT index each prediction matched
    (-1: none or invalid). Per sample, predictions are visited in descending score (ties: lower
    index first); each takes the closest unmatched valid GT if its centre distance is
    ``<= threshold``. Vectorised over samples and thresholds: one step per prediction rank.
    """
    thr = np.asarray(thresholds, np.float64)
    n_b, n_a = pred_score.shape
    n_g = gt_xy.shape[1]
    out = np.full((len(thr), n_b, n_a), -1, np.int64)
    if n_a == 0 or n_g == 0:
        return out
    dist = np.linalg.norm(pred_xy[:, :, None, :] - gt_xy[:, None, :, :], axis=-1)  # [B, A, G]
    dist = np.where(gt_valid[:, None, :], dist, np.inf)
    order = np.argsort(np.where(pred_valid, -pred_score, np.inf), axis=1, kind="stable")  # [B, A]
    taken = np.zeros((len(thr), n_b, n_g), bool)
    rows = np.arange(n_b)
    for k in range(n_a):
        a = order[:, k]
        ok = pred_valid[rows, a]  # [B]
        d = np.where(taken, np.inf, dist[rows, a][None])  # [H, B, G]
        j = d.argmin(-1)  # [H, B]
        hit = (np.take_along_axis(d, j[..., None], -1)[..., 0] <= thr[:, None]) & ok[None]
        out[:, rows, a] = np.where(hit, j, -1)
        hh, bb = np.nonzero(hit)
        taken[hh, bb, j[hh, bb]] = True
    return out


def threshold_match(
    pred_xy: np.ndarray, pred_scores: np.ndarray, pred_mask: np.ndarray, gt_xy: np.ndarray, gt_valid: np.ndarray, config: DetectionConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The class-agnostic matching of ``recall_2m`` / ``precision_2m`` (and of the motion
    metrics, :mod:`uncad.metrics.motion`): predictions whose detection score (best class
    probability of ``pred_scores [B, A, C]``) passes ``config``'s score threshold are kept and
    matched greedily by score to the valid GT centres at ``config.match_distance``
    (:func:`greedy_match`). Returns ``(match [B, A]`` GT index or -1, ``kept [B, A]`` bool)."""
    det = pred_scores.max(-1) if pred_scores.shape[-1] else np.zeros(pred_scores.shape[:2])
    kept = pred_mask & (det >= config.score_threshold if config.score_inclusive else det > config.score_threshold)
    return greedy_match(pred_xy, det, kept, gt_xy, gt_valid, [config.match_distance])[0], kept


def nuscenes_ap(tp: np.ndarray, num_gt: int, min_recall: float = 0.1, min_precision: float = 0.1) -> float:
    """nuScenes ``calc_ap`` of detections sorted by descending score (``tp`` 0/1): precision
    interpolated linearly at 101 recall points 0, 0.01, ..., 1 (0 beyond the last recall reached),
    the bins at or below ``min_recall`` dropped, ``min_precision`` subtracted and clipped at 0,
    mean / (1 - min_precision). NaN without GT; 0 without detections.

    The curve has one point per distinct recall: the precision when that recall was first
    reached (nuScenes hands ``np.interp`` the repeated recalls of false positives too, where its
    result is unspecified; a false positive after the last true positive changes nothing here)."""
    if num_gt == 0:
        return float("nan")
    tp = np.asarray(tp, np.float64)
    if not len(tp):
        return 0.0
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    rec, first = np.unique(ctp / num_gt, return_index=True)  # each recall reached, and when it was first reached
    prec = np.interp(np.linspace(0.0, 1.0, 101), rec, (ctp / (ctp + cfp))[first], right=0.0)
    prec = prec[round(100 * min_recall) + 1 :] - min_precision
    return float(np.clip(prec, 0.0, None).mean() / (1.0 - min_precision))


def _pad_gt(gt_boxes: Sequence[np.ndarray], gt_cls: Sequence[np.ndarray], gt_visible: Optional[Sequence[np.ndarray]], b: int):
    if len(gt_boxes) != b or len(gt_cls) != b or (gt_visible is not None and len(gt_visible) != b):
        raise ContractError(
            f"detection_metrics: expected {b} GT entries, got {len(gt_boxes)} boxes, {len(gt_cls)} classes"
            + ("" if gt_visible is None else f", {len(gt_visible)} visibility arrays")
        )
    g = max((len(x) for x in gt_boxes), default=0)
    xy = np.zeros((b, g, 2))
    cls = np.full((b, g), -1, np.int64)
    valid = np.zeros((b, g), bool)
    vis = np.zeros((b, g), bool)
    for i in range(b):
        bx = np.asarray(gt_boxes[i], np.float64).reshape(-1, 5)
        c = np.asarray(gt_cls[i]).reshape(-1)
        if len(c) != len(bx):
            raise ContractError(f"detection_metrics: gt_cls[{i}]: expected {len(bx)} classes like gt_boxes[{i}], got {len(c)}")
        n = len(bx)
        xy[i, :n], cls[i, :n], valid[i, :n] = bx[:, :2], c, True
        vis[i, :n] = True if gt_visible is None else np.asarray(gt_visible[i], bool).reshape(-1)
    return xy, cls, valid, vis


def detection_metrics(
    pred_boxes: Any,
    pred_scores: Any,
    gt_boxes: Sequence[np.ndarray],
    gt_cls: Sequence[np.ndarray],
    gt_visible: Optional[Sequence[np.ndarray]] = None,
    config: DetectionConfig = DetectionConfig(),
    pred_mask: Any = None,
) -> DetectionResult:
    """Recall / precision at ``config.match_distance`` and centre-distance AP (module docstring).

    pred_boxes [B, A, 5], pred_scores [B, A, C] probabilities, pred_mask [B, A] bool or None;
    gt_boxes / gt_cls / gt_visible: B arrays ``[G_b, 5]`` / ``[G_b]`` int / ``[G_b]`` bool
    (``gt_visible`` None = every GT visible, so ``recall_2m == recall_2m_all``).
    """
    boxes, scores = _np(pred_boxes).astype(np.float64), _np(pred_scores).astype(np.float64)
    nc = config.num_classes
    if boxes.ndim != 3 or boxes.shape[-1] != 5 or scores.shape != boxes.shape[:2] + (nc,):
        raise ContractError(
            f"detection_metrics: expected pred_boxes [B, A, 5] and pred_scores [B, A, {nc}], " f"got {boxes.shape} and {scores.shape}"
        )
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise ContractError("detection_metrics: pred_boxes/pred_scores: expected finite values, got NaN or inf")
    if scores.size and (scores.min() < 0 or scores.max() > 1):
        raise ContractError("detection_metrics: pred_scores: expected probabilities in [0, 1] (sigmoid of the logits), got values outside")
    b = boxes.shape[0]
    mask = np.ones(boxes.shape[:2], bool) if pred_mask is None else _np(pred_mask).astype(bool)
    if mask.shape != boxes.shape[:2]:
        raise ContractError(f"detection_metrics: pred_mask: expected shape {boxes.shape[:2]}, got {mask.shape}")
    g_xy, g_cls, g_valid, g_vis = _pad_gt(gt_boxes, gt_cls, gt_visible, b)
    p_xy = boxes[..., :2]

    # Recall / precision: class-agnostic, at the selection's score threshold.
    m, kept = threshold_match(p_xy, scores, mask, g_xy, g_valid, config)  # [B, A]
    det = scores.max(-1) if nc else np.zeros(boxes.shape[:2])
    matched_gt = np.zeros_like(g_valid)
    bb, aa = np.nonzero(m >= 0)
    matched_gt[bb, m[bb, aa]] = True
    n_gt, n_vis, n_kept, n_tp = int(g_valid.sum()), int((g_valid & g_vis).sum()), int(kept.sum()), int((m >= 0).sum())
    ratio = lambda a, d: a / d if d else float("nan")  # noqa: E731
    recall_vis = ratio(int((matched_gt & g_vis).sum()), n_vis)
    recall_all = ratio(int(matched_gt.sum()), n_gt)
    precision = ratio(n_tp, n_kept)

    # AP per class: arg-max label, that class's probability as the score, greedy by score.
    label = scores.argmax(-1) if nc else np.zeros(boxes.shape[:2], np.int64)
    top = np.take_along_axis(scores, label[..., None], -1)[..., 0] if nc else det
    names = [AgentClass(c).name.lower() if c < len(AgentClass) else str(c) for c in range(nc)]
    ap, ap_class, num_gt_class = {}, {}, {}
    for c in range(nc):
        p_ok = mask & (label == c)
        g_ok = g_valid & (g_cls == c)
        n_c = int(g_ok.sum())
        num_gt_class[names[c]] = n_c
        match = greedy_match(p_xy, top, p_ok, g_xy, g_ok, config.ap_thresholds)  # [H, B, A]
        order = np.argsort(-top[p_ok], kind="stable")
        ap[names[c]] = {
            t: nuscenes_ap((match[h][p_ok] >= 0)[order], n_c, config.min_recall, config.min_precision)
            for h, t in enumerate(config.ap_thresholds)
        }
        ap_class[names[c]] = float(np.mean(list(ap[names[c]].values()))) if n_c else float("nan")
    finite = [v for v in ap_class.values() if np.isfinite(v)]
    return DetectionResult(
        recall_vis,
        recall_all,
        precision,
        float(np.mean(finite)) if finite else float("nan"),
        ap,
        ap_class,
        n_gt,
        n_vis,
        num_gt_class,
        n_kept,
        n_tp,
        config,
    )


def gt_visibility(samples: Sequence) -> Optional[list]:
    """Per sample, ``[G]`` bool: GT agents visible in the sample's own input raster
    (:func:`visible_in_raster`); None when a sample has no sensor raster
    (camera sources)."""
    out = []
    for s in samples:
        raster = getattr(s.inputs, "raster", None)
        if raster is None or np.ndim(raster) != 3 or np.shape(raster)[0] <= int(Channel.AGENTS_T0):
            return None
        out.append(visible_in_raster(raster, s.targets.agent_boxes))
    return out


__all__ = [
    "DetectionConfig",
    "DetectionResult",
    "detection_metrics",
    "greedy_match",
    "threshold_match",
    "nuscenes_ap",
    "visible_in_raster",
    "gt_visibility",
]
