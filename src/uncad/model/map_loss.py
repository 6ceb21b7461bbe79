"""Map losses of MUE: focal classification, Laplace NLL (or L1 for the baseline), direction.

Every decoder layer is matched to the GT on its own (permutation-equivalent Hungarian matching,
:mod:`uncad.model.matching`) and the layer losses are summed. Regression works in normalised ROI
units, as the authors' code does; each term is divided by the number of matched elements of
the batch (at least 1, so samples without any map element still give a finite loss that trains
the class logits towards "no element").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from ..batch import TargetBatch
from ..errors import ConfigError, ContractError
from ..predictions import MapPrediction
from ..scene import ROI_X, ROI_Y
from .laplace import laplace_nll
from .layers import Extent, normalise_xy, sigmoid_focal_loss
from .matching import MapMatch, MatchConfig, match_map


@dataclass(frozen=True)
class MapLossConfig:
    """Weights follow the VAD end-to-end configuration (map cls 0.8, points 1.0, direction
    0.005) and UncAD's NLL weight 0.25.

    roi                 metres the normalised coordinates span (must equal the head's)
    cls_weight          focal classification loss
    l1_weight           baseline (deterministic head) L1 on points
    nll_weight          Laplace NLL on points (laplace head)
    nll_beta            0 = the paper's NLL. beta > 0: each coordinate's NLL weighted by its own b**beta
                        (no gradient through the weight), divided by the weights' mean over the matched
                        points, as beta-NLL (Seitzer et al., ICLR 2022) does for the Gaussian: the NLL's
                        1/b no longer lets the confident points outweigh the uncertain ones in the mean's
                        gradient (beta = 1: every coordinate's mean gets the same pull, as under L1),
                        and the optimum of b for a given mean is unchanged
    dir_weight          1 - cosine between predicted and GT segment directions
    dense_cls_weight    per-cell focal loss of the dense query-selection head (query_init="dense")
    dense_reg_weight    its per-cell polyline L1 (normalised units, the better of both directions)
    dense_field_weight  its offset-field L1 (``MapHeadConfig.offset_field``; metres / field_range)
    field_range         metres, must equal the head's ``field_range``
    focal_alpha/gamma   focal loss parameters
    match               matching-cost configuration
    """

    roi: Extent = (ROI_X, ROI_Y)
    cls_weight: float = 0.8
    l1_weight: float = 1.0
    nll_weight: float = 0.25
    nll_beta: float = 0.0
    dir_weight: float = 0.005
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match: MatchConfig = field(default_factory=MatchConfig)
    dense_cls_weight: float = 1.0
    dense_reg_weight: float = 1.0
    dense_field_weight: float = 1.0
    field_range: float = 6.0

    def __post_init__(self) -> None:
        beta = self.nll_beta
        if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not (0.0 <= beta <= 1.0):
            raise ConfigError(f"MapLossConfig.nll_beta: expected a number in [0, 1] (0 = the paper's NLL), got {beta!r}")


def _roi_size(ref: Tensor, roi: Extent) -> Tensor:
    (x0, x1), (y0, y1) = roi
    return ref.new_tensor([x1 - x0, y1 - y0])


def layer_map_loss(pred: MapPrediction, targets: TargetBatch, cfg: MapLossConfig) -> tuple[dict[str, Tensor], MapMatch]:
    """Unweighted per-layer terms ``{"cls", "reg", "dir"}`` (scalars) and the layer's matching.

    ``reg`` is the Laplace NLL when ``pred.scale`` is given, else the L1 distance; both summed
    over points and coordinates, in normalised ROI units, divided by the matched-element count.
    """
    match = match_map(pred.points, pred.logits, targets.map_points, targets.map_cls, targets.map_mask, cfg.roi, cfg.match)
    num = max(match.num, 1)
    cls_target = torch.zeros_like(pred.logits)
    if match.num:
        cls_target[match.batch, match.pred, targets.map_cls[match.batch, match.gt].long()] = 1.0
    cls = sigmoid_focal_loss(pred.logits, cls_target, cfg.focal_alpha, cfg.focal_gamma).sum() / num
    pts = pred.points[match.batch, match.pred]  # [K, P, 2] metres
    size = _roi_size(pts, cfg.roi)
    mu_n, gt_n = normalise_xy(pts, cfg.roi), normalise_xy(match.target, cfg.roi)
    if pred.scale is not None:
        b_n = pred.scale[match.batch, match.pred] / size
        nll = laplace_nll(gt_n, mu_n, b_n)
        if cfg.nll_beta > 0:
            w = b_n.detach().float() ** cfg.nll_beta
            nll = nll * (w / w.mean().clamp_min(1e-12)).to(nll.dtype)
        reg = nll.sum() / num
    else:
        reg = (mu_n - gt_n).abs().sum() / num
    # Directions in metres: the normalised frame stretches x and y differently.
    d_pred, d_gt = pts.diff(dim=1), match.target.diff(dim=1)
    direction = (1.0 - F.cosine_similarity(d_pred, d_gt, dim=-1, eps=1e-6)).sum() / num
    return {"cls": cls, "reg": reg, "dir": direction}, match


def _polyline_distance(centres: Tensor, polylines: Tensor, spacing: float = 0.5, max_split: int = 16, nearest: bool = False):
    """Distance ``[B, L, G]`` from each of ``centres [L, 2]`` to each polyline ``[B, G, P, 2]``.

    Segments are split into ``k`` equal parts (``k`` the smallest number that makes every part
    of the batch at most ``2 * spacing`` long, capped at ``max_split``) and the distance is
    taken to the nearest of those points with one ``cdist``: at most ``spacing`` metres above
    the exact distance to the segments (exact at the points), at a tenth of the exact
    computation's CPU time. With ``nearest`` also returns that nearest point ``[B, L, G, 2]``.
    """
    b, g, p, _ = polylines.shape
    seg = polylines[:, :, 1:] - polylines[:, :, :-1]  # [B, G, S, 2]
    longest = float(seg.norm(dim=-1).max()) if seg.numel() else 0.0
    k = int(min(max(1, math.ceil(longest / (2 * spacing))), max_split))
    frac = torch.arange(k, device=polylines.device, dtype=polylines.dtype) / k  # [k]
    dense = polylines[:, :, :-1, None] + seg[:, :, :, None] * frac[:, None]  # [B, G, S, k, 2]
    dense = torch.cat([dense.flatten(2, 3), polylines[:, :, -1:]], dim=2)  # [B, G, S*k + 1, 2]
    d = torch.cdist(centres.to(polylines.dtype).unsqueeze(0).expand(b, -1, -1), dense.flatten(1, 2))
    dist, idx = d.view(b, -1, g, dense.shape[2]).min(-1)  # [B, L, G]
    if not nearest:
        return dist
    pts = dense.unsqueeze(1).expand(-1, dist.shape[1], -1, -1, -1).gather(3, idx[..., None, None].expand(-1, -1, -1, 1, 2)).squeeze(3)
    return dist, pts  # and the nearest point [B, L, G, 2]


def dense_map_loss(dense, targets: TargetBatch, cfg: MapLossConfig = MapLossConfig()) -> dict[str, Tensor]:
    """Loss of the dense query-selection head (:class:`uncad.model.map_head.DenseMapOutput`).

    A cell is positive for class c when a GT element of class c passes within half the cell
    diagonal of the cell centre (distance to its segments, not only to its sampled points, so a
    long element with sparse points still marks every cell it crosses); its regression target is the nearest such element (any
    class), compared in the better of its two point orders. Focal loss over every (cell, class),
    divided by the number of positive pairs; L1 summed over points and coordinates (normalised
    ROI units), averaged over positive cells. Returns unweighted ``{"cls", "reg"}``.
    """
    logits, pts = dense.logits, dense.points  # [B, C, L], [B, L, P, 2]
    b, c, n = logits.shape
    gt, gcls, gmask = targets.map_points, targets.map_cls.long(), targets.map_mask
    if gt.shape[1] == 0 or not bool(gmask.any()):
        return {
            "cls": sigmoid_focal_loss(logits, torch.zeros_like(logits), cfg.focal_alpha, cfg.focal_gamma).sum(),
            "reg": logits.sum() * 0.0,
        }
    radius = 0.5 * math.hypot(*dense.cell)
    field_loss = None
    if dense.field is not None:
        d, near_pts = _polyline_distance(dense.centres.to(gt.dtype), gt, nearest=True)  # [B, L, G], [B, L, G, 2]
        field_loss = _field_loss(dense, d, near_pts, gcls, gmask, cfg)
    else:
        d = _polyline_distance(dense.centres.to(gt.dtype), gt)  # [B, L, G]
    d = d.masked_fill(~gmask.unsqueeze(1), float("inf"))  # [B, L, G]
    near = d <= radius
    onehot = F.one_hot(gcls.clamp(0, c - 1), c).to(logits.dtype) * gmask.unsqueeze(-1)  # [B, G, C]
    target = (torch.einsum("blg,bgc->bcl", near.to(logits.dtype), onehot) > 0).to(logits.dtype)
    num = max(int(target.sum()), 1)
    cls = sigmoid_focal_loss(logits, target, cfg.focal_alpha, cfg.focal_gamma).sum() / num
    pos = near.any(-1)  # [B, L]
    if not bool(pos.any()):
        out = {"cls": cls, "reg": pts.sum() * 0.0}
        if field_loss is not None:
            out["field"] = field_loss
        return out
    g = d.argmin(-1)  # nearest element per cell
    bi, li = pos.nonzero(as_tuple=True)
    tgt = gt[bi, g[bi, li]]  # [K, P, 2] metres
    pred_n, tgt_n = normalise_xy(pts[bi, li], cfg.roi), normalise_xy(tgt, cfg.roi)
    l1 = torch.minimum((pred_n - tgt_n).abs().sum((-1, -2)), (pred_n - tgt_n.flip(-2)).abs().sum((-1, -2)))
    out = {"cls": cls, "reg": l1.mean()}
    if field_loss is not None:
        out["field"] = field_loss
    return out


def _field_loss(dense, d: Tensor, near_pts: Tensor, gcls: Tensor, gmask: Tensor, cfg: "MapLossConfig") -> Tensor:
    """L1 (metres / field range) between the predicted offset field and the vector from each cell
    to the nearest GT point of each class, over (cell, class) pairs within the field range."""
    field = dense.field  # [B, C, L, 2]
    c = field.shape[1]
    rng = cfg.field_range
    dist_c, vec_c = [], []
    for k in range(c):  # C = 3 classes: a loop of three masked minima
        dk = d.masked_fill(~(gmask & (gcls == k)).unsqueeze(1), float("inf"))  # [B, L, G]
        m, j = dk.min(-1)
        dist_c.append(m)
        vec_c.append(near_pts.gather(2, j[..., None, None].expand(-1, -1, 1, 2)).squeeze(2))
    dist, near = torch.stack(dist_c, 1), torch.stack(vec_c, 1)  # [B, C, L], [B, C, L, 2]
    target = near - dense.centres.to(near.dtype)
    use = (dist <= rng).to(field.dtype)
    return ((field - target).abs().sum(-1) * use).sum() / (use.sum().clamp_min(1.0) * rng)


def map_loss(layers: list, targets: TargetBatch, cfg: MapLossConfig = MapLossConfig(), dense=None) -> dict[str, Tensor]:
    """MUE map loss summed over decoder layers.

    layers: list of :class:`MapPrediction` (one per decoder layer, metres); targets: TargetBatch
    with ``map_points [B, G, P, 2]``, ``map_cls [B, G]``, ``map_mask [B, G]``.
    Returns weighted scalars ``map_cls``, ``map_reg`` (``map_nll`` or ``map_l1`` also present, the
    same value, to name which one ran), ``map_dir`` and their sum ``map_total``; with ``dense``
    (the dense query-selection output) also ``map_dense_cls`` and ``map_dense_reg``, included in
    ``map_total``.
    """
    if not layers:
        raise ContractError("map_loss.layers: expected at least one MapPrediction, got an empty list")
    laplace = layers[-1].scale is not None
    if any((p.scale is not None) != laplace for p in layers):
        raise ContractError("map_loss.layers: expected every layer with a Laplace scale or none of them, got a mix")
    totals = {"cls": 0.0, "reg": 0.0, "dir": 0.0}
    for pred in layers:
        terms, _ = layer_map_loss(pred, targets, cfg)
        for k, v in terms.items():
            totals[k] = totals[k] + v
    reg_w = cfg.nll_weight if laplace else cfg.l1_weight
    out = {
        "map_cls": cfg.cls_weight * totals["cls"],
        "map_reg": reg_w * totals["reg"],
        "map_dir": cfg.dir_weight * totals["dir"],
    }
    out["map_nll" if laplace else "map_l1"] = out["map_reg"]
    out["map_total"] = out["map_cls"] + out["map_reg"] + out["map_dir"]
    if dense is not None:
        terms = dense_map_loss(dense, targets, cfg)
        out["map_dense_cls"] = cfg.dense_cls_weight * terms["cls"]
        out["map_dense_reg"] = cfg.dense_reg_weight * terms["reg"]
        out["map_total"] = out["map_total"] + out["map_dense_cls"] + out["map_dense_reg"]
        if "field" in terms:
            out["map_dense_field"] = cfg.dense_field_weight * terms["field"]
            out["map_total"] = out["map_total"] + out["map_dense_field"]
    return out


__all__ = ["MapLossConfig", "map_loss", "layer_map_loss", "dense_map_loss"]
