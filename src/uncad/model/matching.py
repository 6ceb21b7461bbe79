"""Permutation-equivalent Hungarian matching of predicted map elements to ground truth.

A GT polyline has no canonical point order: an open polyline (divider, boundary) is the same in
both directions; a closed crossing outline is the same from every start point in both
directions. As in MapTR, each prediction is compared with every equivalent order of each GT
element and the cheapest one is used both for the assignment cost and for the losses.

Closed outlines come in two layouts and both are handled: the first point repeated at the end
(``geometry.resample_polyline`` of a closed ring: P - 1 distinct points) or P distinct points.

Costs are computed for the whole batch at once; only ``linear_sum_assignment`` runs per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from ..errors import ContractError
from ..scene import MapClass
from .layers import Extent, normalise_xy


@dataclass(frozen=True)
class MatchConfig:
    """Matching-cost weights (MapTR/VAD assigner: focal class cost 2.0, ordered-points L1 5.0).

    cost_cls      weight of the focal classification cost
    cost_pts      weight of the L1 cost, summed over points and coordinates, normalised ROI units
    focal_alpha   focal cost alpha
    focal_gamma   focal cost gamma
    closed_eps    metres: first and last point closer than this = a ring with a repeated endpoint
    """

    cost_cls: float = 2.0
    cost_pts: float = 5.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    closed_eps: float = 1e-3


@dataclass(frozen=True)
class MapMatch:
    """Matched (prediction, GT) pairs of a batch, flattened over samples; K pairs.

    batch  [K] int64 sample index
    pred   [K] int64 prediction (query) index
    gt     [K] int64 GT element index (into ``TargetBatch.map_points[batch]``)
    target [K, P, 2] float GT points in metres, in the equivalent order closest to the prediction
    """

    batch: Tensor
    pred: Tensor
    gt: Tensor
    target: Tensor

    @property
    def num(self) -> int:
        return int(self.batch.numel())


def _order_tables(p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index tables ``[2P, P]`` for open polylines, rings of P distinct points and rings whose
    last point repeats the first, plus how many rows of each are genuine orders."""
    k = np.arange(p)
    open_idx = np.tile(k, (2 * p, 1))
    open_idx[1::2] = k[::-1]  # rows alternate forward / reversed; only rows 0, 1 are used
    starts = np.arange(p)[:, None]
    ring = np.concatenate([(starts + k) % p, (starts - k) % p])  # every start x both directions
    n = p - 1  # distinct points of a ring whose endpoint repeats
    ring_rep = np.zeros((2 * p, p), dtype=np.int64)
    s = np.arange(n)[:, None]
    fwd, bwd = (s + k[:-1]) % n, (s - k[:-1]) % n
    ring_rep[:n, :-1], ring_rep[n : 2 * n, :-1] = fwd, bwd
    ring_rep[: 2 * n, -1] = ring_rep[: 2 * n, 0]  # close the ring again
    ring_rep[2 * n :] = ring_rep[0]  # filler rows (masked out)
    return open_idx, ring, ring_rep


def equivalent_orders(points: Tensor, closed: Tensor, closed_eps: float = 1e-3) -> tuple[Tensor, Tensor]:
    """All equivalent point orders of GT elements.

    points [..., P, 2] metres; closed [...] bool (True for crossings).
    Returns (orders [..., 2P, P, 2], valid [..., 2P] bool). Open elements have 2 valid orders
    (forward, reversed); rings 2P, or 2(P - 1) when the last point repeats the first.
    """
    p = points.shape[-2]
    open_idx, ring, ring_rep = (torch.as_tensor(t, device=points.device) for t in _order_tables(p))
    repeated = (points[..., 0, :] - points[..., -1, :]).norm(dim=-1) < closed_eps
    closed = closed.bool()
    kind = closed.long() + (closed & repeated).long()  # 0 open, 1 ring, 2 ring with repeat
    tables = torch.stack([open_idx, ring, ring_rep])  # [3, 2P, P]
    idx = tables[kind]  # [..., 2P, P]
    nvalid = torch.tensor([2, 2 * p, 2 * (p - 1)], device=points.device)[kind]
    valid = torch.arange(2 * p, device=points.device) < nvalid.unsqueeze(-1)
    gathered = torch.gather(points.unsqueeze(-3).expand(*idx.shape, 2), -2, idx.unsqueeze(-1).expand(*idx.shape, 2))
    return gathered, valid


def focal_cost(logits: Tensor, alpha: float, gamma: float, eps: float = 1e-8) -> Tensor:
    """Per-class focal matching cost ``[..., C]`` (positive minus negative focal term)."""
    p = logits.sigmoid()
    neg = -(1 - alpha) * p.pow(gamma) * torch.log(1 - p + eps)
    pos = -alpha * (1 - p).pow(gamma) * torch.log(p + eps)
    return pos - neg


@torch.no_grad()
def match_map(
    points: Tensor,
    logits: Tensor,
    gt_points: Tensor,
    gt_cls: Tensor,
    gt_mask: Tensor,
    roi: Extent,
    cfg: MatchConfig = MatchConfig(),
) -> MapMatch:
    """Hungarian matching of predictions to GT, with permutation-equivalent point orders.

    points [B, Q, P, 2] metres, logits [B, Q, C]; gt_points [B, G, P, 2] metres, gt_cls [B, G],
    gt_mask [B, G] bool (True = real element). Cost = ``cost_cls`` * focal class cost +
    ``cost_pts`` * min over orders of the L1 distance summed over points and coordinates in
    normalised ROI units. Returns a :class:`MapMatch` (gradient-free).
    """
    b, q, p, _ = points.shape
    if gt_points.ndim != 4 or gt_points.shape[0] != b or gt_points.shape[-1] != 2:
        raise ContractError(f"TargetBatch.map_points: expected [{b}, G, {p}, 2], got {tuple(gt_points.shape)}")
    g = gt_points.shape[1]
    if g and gt_points.shape[2] != p:
        raise ContractError(
            f"TargetBatch.map_points: expected {p} points per element (the map head's num_points), got {gt_points.shape[2]}"
        )
    empty = MapMatch(*(torch.zeros(0, dtype=torch.long, device=points.device),) * 3, points.new_zeros(0, p, 2))
    if g == 0 or not bool(gt_mask.any()):
        return empty
    # A diverged head (NaN/inf) would otherwise reach the assignment solver as a bare ValueError.
    if not (bool(torch.isfinite(points).all()) and bool(torch.isfinite(logits).all())):
        raise ContractError("match_map.points/logits: expected finite predictions, got NaN or inf (a diverged map head?)")
    pred_n = normalise_xy(points, roi).flatten(2)  # [B, Q, 2P]
    # Both directions of every element first; only crossings need all 2P orders, so they are
    # gathered into their own [R, 2P, P, 2] block instead of padding every element to 2P orders.
    both = torch.stack([gt_points, gt_points.flip(-2)], dim=2)  # [B, G, 2, P, 2] metres
    l1_open = torch.cdist(pred_n, normalise_xy(both, roi).flatten(3).flatten(1, 2), p=1).view(b, q, g, 2)
    l1_min, best_open = l1_open.min(dim=-1)  # [B, Q, G]
    rb, rg = ((gt_cls == int(MapClass.PED_CROSSING)) & gt_mask).nonzero(as_tuple=True)
    ring_orders = ring_best = None
    if rb.numel():
        ring_orders, ring_valid = equivalent_orders(gt_points[rb, rg], torch.ones_like(rb, dtype=torch.bool), cfg.closed_eps)
        l1_ring = torch.cdist(pred_n[rb], normalise_xy(ring_orders, roi).flatten(2), p=1)  # [R, Q, 2P]
        ring_min, ring_best = l1_ring.masked_fill(~ring_valid.unsqueeze(1), float("inf")).min(dim=-1)  # [R, Q]
        l1_min[rb, :, rg] = ring_min
    cls_cost = focal_cost(logits, cfg.focal_alpha, cfg.focal_gamma)  # [B, Q, C]
    cls_cost = torch.gather(cls_cost, 2, gt_cls.long().clamp_min(0).unsqueeze(1).expand(b, q, g))
    cost = (cfg.cost_cls * cls_cost + cfg.cost_pts * l1_min).float().cpu().numpy()  # numpy has no bfloat16
    masks = gt_mask.cpu().numpy()
    bi, pi, gi = [], [], []
    for s in range(b):  # the assignment itself is inherently per sample
        cols = np.flatnonzero(masks[s])
        if cols.size == 0:
            continue
        r, c = linear_sum_assignment(cost[s][:, cols])
        bi.append(np.full(r.size, s))
        pi.append(r)
        gi.append(cols[c])
    if not bi:
        return empty
    dev = points.device
    bt, pt, gt = (torch.as_tensor(np.concatenate(a), dtype=torch.long, device=dev) for a in (bi, pi, gi))
    target = both[bt, gt, best_open[bt, pt, gt]]
    if ring_orders is not None:
        ring_index = torch.full((b, g), -1, dtype=torch.long, device=dev)
        ring_index[rb, rg] = torch.arange(rb.numel(), device=dev)
        ri = ring_index[bt, gt]
        rc = ri.clamp_min(0)
        target = torch.where((ri >= 0).view(-1, 1, 1), ring_orders[rc, ring_best[rc, pt]], target)
    return MapMatch(batch=bt, pred=pt, gt=gt, target=target)


__all__ = ["MatchConfig", "MapMatch", "match_map", "equivalent_orders", "focal_cost"]
