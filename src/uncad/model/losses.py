"""Losses of the agent, motion and planning heads (DESIGN.md §6); map losses live in :mod:`.map_loss`.

* detection (every decoder layer): Hungarian matching (focal class cost + L1 box cost), sigmoid
  focal classification and L1 box regression on ``[x/Sx, y/Sy, sin yaw, cos yaw, log l, log w]``
  (centre in normalised ROI units so metres do not swamp the angle and size terms);
* motion (last layer's matches): winner-takes-all by final-step error (the last *valid* GT step),
  L1 on the winner's valid steps, cross-entropy on the mode logits;
* detection velocity (``AgentHeadConfig.velocity``): Huber loss in m/s of the matched agents'
  velocity, per layer and at the dense head's peak cells (:func:`velocity_loss`);
* planning: the GT command's N_e modes, winner by final-step error, L1 on the winner, sigmoid
  focal (or, with ``plan_cls_loss="ce"``, softmax cross-entropy) on the mode scores; VAD's
  constraint losses on every mode of the GT command against the *detached* confident
  predictions: ego-boundary distance, ego-agent collision, heading vs the nearest divider
  direction.

Every term is masked for padded agents/map elements and missing future steps, and normalised by
a count clamped to >= 1 so an empty batch gives a finite zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from ..batch import TargetBatch
from ..errors import ConfigError, ContractError
from ..predictions import AgentPrediction, MapPrediction, PlanCandidates
from ..scene import MapClass
from .layers import Extent, sigmoid_focal_loss
from .matching import focal_cost


PLAN_CLS_LOSSES = ("focal", "ce")


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (VAD end-to-end values) and the constraint-loss geometry (metres).

    det_cls / det_box         detection focal classification / L1 box (per layer)
    det_vel                   Huber loss of the velocity (m/s, both axes summed) of matched
                              agents, per layer, for a head that estimates it
                              (``AgentHeadConfig.velocity``; :func:`velocity_loss`)
    vel_beta                  m/s where the velocity loss turns from quadratic to linear
    dense_det_cls / dense_det_box / dense_det_vel  CenterNet heatmap / box / velocity losses of
                              the dense agent proposals
    dense_box_radius          metres: besides each GT agent's peak cell, every cell whose centre is
                              this close to a GT centre regresses the box of its nearest such GT
                              (0 = the peak cell only, CenterNet), so that the regressed centres
                              of neighbouring cells agree and ``proposal_nms="centre"`` can tell
                              one agent from two
    match_cls / match_box     Hungarian cost weights
    motion_reg / motion_cls   motion L1 / mode cross-entropy
    plan_reg / plan_cls       plan L1 1.0 / plan score focal 0.5
    plan_boundary / plan_collision / plan_direction   constraint losses 1.5 / 1.5 / 1.0
    focal_alpha / focal_gamma focal parameters
    map_score_min             predicted map elements count as confident at this score
    agent_score_min           predicted agents count as confident at this score
    boundary_margin           plan points closer than this to a boundary point are penalised
    collision_lon / collision_lat   box around each plan point (ego x / y half-extents) in
                              which a confident agent's top-1 motion point is penalised
    direction_distance        dividers farther than this from a plan point give no heading loss
    min_heading_step          plan steps shorter than this carry no heading (standing still)
    plan_cls_loss             "focal": per-mode sigmoid focal on the one-hot winner (SparseDrive);
                              "ce": softmax cross-entropy over the command's modes, which trains
                              exactly the ranking that the top-scored plan and UCAS read
    """

    det_cls: float = 2.0
    det_box: float = 0.25
    det_vel: float = 0.5
    dense_det_cls: float = 1.0
    dense_det_box: float = 1.0
    dense_det_vel: float = 2.0
    dense_box_radius: float = 0.0
    vel_beta: float = 1.0
    match_cls: float = 2.0
    match_box: float = 0.25
    motion_reg: float = 0.2
    motion_cls: float = 0.2
    plan_reg: float = 1.0
    plan_cls: float = 0.5
    plan_boundary: float = 1.5
    plan_collision: float = 1.5
    plan_direction: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    map_score_min: float = 0.5
    agent_score_min: float = 0.5
    boundary_margin: float = 1.0
    collision_lon: float = 3.0
    collision_lat: float = 1.5
    direction_distance: float = 2.0
    min_heading_step: float = 0.1
    plan_cls_loss: str = "focal"

    def __post_init__(self) -> None:
        if self.plan_cls_loss not in PLAN_CLS_LOSSES:
            raise ConfigError(f"LossConfig.plan_cls_loss: expected one of {PLAN_CLS_LOSSES}, got {self.plan_cls_loss!r}")
        if not (isinstance(self.dense_box_radius, (int, float)) and 0 <= self.dense_box_radius <= 10):
            raise ConfigError(f"LossConfig.dense_box_radius: expected metres in [0, 10], got {self.dense_box_radius!r}")


def box_features(boxes: Tensor, roi: Extent) -> Tensor:
    """``[..., 5]`` (x, y, yaw, l, w) -> ``[..., 6]`` regression space (see module docstring)."""
    (x0, x1), (y0, y1) = roi
    x = (boxes[..., 0] - x0) / (x1 - x0)
    y = (boxes[..., 1] - y0) / (y1 - y0)
    size = boxes[..., 3:5].clamp_min(1e-3).log()
    return torch.stack([x, y, boxes[..., 2].sin(), boxes[..., 2].cos(), size[..., 0], size[..., 1]], dim=-1)


@torch.no_grad()
def hungarian(cost: Tensor, gt_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-sample optimal assignment of ``cost [B, Q, G]`` over the real GT columns ``gt_mask [B, G]``.

    Returns flattened ``(batch, pred, gt)`` long tensors of the matched pairs.
    """
    # float(): numpy has no bfloat16, the dtype of the cost under CPU bf16 autocast.
    c, m = cost.detach().float().cpu().numpy(), gt_mask.cpu().numpy()
    if not np.isfinite(np.where(m[:, None, :], c, 0.0)).all():  # padded GT columns are never read
        raise ContractError("hungarian.cost: expected finite matching costs, got NaN or inf (diverged predictions?)")
    bi, pi, gi = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for s in range(c.shape[0]):  # the assignment itself is inherently per sample
        cols = np.flatnonzero(m[s])
        if cols.size:
            r, k = linear_sum_assignment(c[s][:, cols])
            bi.append(np.full(r.size, s))
            pi.append(r)
            gi.append(cols[k])
    return tuple(torch.as_tensor(np.concatenate(a), dtype=torch.long, device=cost.device) for a in (bi, pi, gi))


def velocity_loss(pred: Tensor, gt: Tensor, beta: float = 1.0) -> Tensor:
    """Mean over rows of the Huber loss (smooth L1, ``beta`` m/s; both axes summed) of ``pred
    [N, 2]`` against ``gt [N, 2]`` m/s; rows whose GT velocity is not finite are left out. 0 (with
    a gradient path) without rows.

    Not plain L1: most agents stand still, so L1's constant optimum is the median, 0, and an L1
    head stays there (measured: a 1,000-step run predicted |v| = 0.01 m/s against 1.3 m/s). Near
    0 the Huber gradient shrinks with the error, so the moving agents' errors drive the head."""
    ok = torch.isfinite(gt).all(-1)
    target = torch.where(ok[:, None], gt, torch.zeros_like(gt)).to(pred.dtype)
    err = F.smooth_l1_loss(pred, target, reduction="none", beta=beta).sum(-1) * ok
    return err.sum() / ok.sum().clamp_min(1)


def detection_loss(
    boxes: Tensor, logits: Tensor, targets: TargetBatch, roi: Extent, cfg: LossConfig, velocity: Tensor | None = None
) -> tuple[dict, tuple]:
    """One decoder layer: boxes [B, A, 5], logits [B, A, C], optional velocity [B, A, 2] m/s ->
    ({"det_cls", "det_box"} and, with a velocity, "det_vel"; matches). The matching does not read
    the velocity."""
    b, a, c = logits.shape
    gt_mask = targets.agent_mask
    pf, gf = box_features(boxes, roi), box_features(targets.agent_boxes, roi)
    if targets.agent_boxes.shape[1]:
        cls_cost = focal_cost(logits.detach(), cfg.focal_alpha, cfg.focal_gamma)
        cls_cost = torch.gather(cls_cost, 2, targets.agent_cls.long().unsqueeze(1).expand(b, a, -1))
        cost = cfg.match_cls * cls_cost + cfg.match_box * torch.cdist(pf.detach(), gf, p=1)
        match = hungarian(cost, gt_mask)
    else:
        match = hungarian(logits.new_zeros(b, a, 0), gt_mask)
    bi, pi, gi = match
    num = max(int(bi.numel()), 1)
    onehot = torch.zeros_like(logits)
    onehot[bi, pi, targets.agent_cls[bi, gi].long()] = 1.0
    cls = sigmoid_focal_loss(logits, onehot, cfg.focal_alpha, cfg.focal_gamma).sum() / num
    box = (pf[bi, pi] - gf[bi, gi]).abs().sum() / num
    out = {"det_cls": cfg.det_cls * cls, "det_box": cfg.det_box * box}
    if velocity is not None:
        out["det_vel"] = cfg.det_vel * velocity_loss(velocity[bi, pi], targets.agent_vel[bi, gi], cfg.vel_beta)
    return out, match


def dense_agent_loss(
    dense,
    targets: TargetBatch,
    roi: Extent,
    sigma: float = 1.0,
    alpha: float = 2.0,
    beta: float = 4.0,
    vel_beta: float = 1.0,
    box_radius: float = 0.0,
) -> dict:
    """CenterNet loss of the dense agent proposal head (:class:`uncad.model.motion.DenseAgentOutput`).

    Heatmap target per class: ``exp(-d^2 / 2 sigma^2)`` of the distance from each cell centre to
    the nearest GT centre of that class, 1 at the cell nearest to each GT centre (its peak).
    Penalty-reduced focal loss (``(1 - p)^alpha log p`` at peaks, ``(1 - y)^beta p^alpha log(1 - p)``
    elsewhere) divided by the number of peaks; L1 on :func:`box_features` of the peak cell's box,
    averaged over GT agents inside the ROI (with ``box_radius > 0``, also of every other cell
    within ``box_radius`` metres of a GT centre, against its nearest GT; averaged over all
    regressed cells); with a per-cell velocity (``dense.velocity``), the
    Huber loss of the peak cell's velocity (m/s, :func:`velocity_loss`) too. Returns unweighted ``{"cls", "box"}`` (+ ``"vel"``).
    """
    logits = dense.logits.flatten(2)  # [B, C, L]
    b, c, n = logits.shape
    centres = dense.centres.to(logits.dtype)  # [L, 2]
    gt, gcls = targets.agent_boxes[..., :2].to(logits.dtype), targets.agent_cls.long().clamp(0, c - 1)
    (x0, x1), (y0, y1) = roi
    inside = targets.agent_mask & (gt[..., 0] > x0) & (gt[..., 0] < x1) & (gt[..., 1] > y0) & (gt[..., 1] < y1)
    p = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    if gt.shape[1] == 0 or not bool(inside.any()):
        neg = -(p.pow(alpha) * (1 - p).log()).sum()
        out = {"cls": neg, "box": logits.sum() * 0.0}
        if dense.velocity is not None:
            out["vel"] = dense.velocity.sum() * 0.0
        return out
    d2 = ((centres[None, :, None, :] - gt[:, None, :, :]) ** 2).sum(-1)  # [B, L, G]
    g = torch.exp(-d2 / (2 * sigma * sigma)) * inside[:, None, :]
    onehot = F.one_hot(gcls, c).to(logits.dtype) * inside[..., None]  # [B, G, C]
    heat = (g[:, None, :, :] * onehot.transpose(1, 2)[:, :, None, :]).amax(-1)  # [B, C, L]
    peak_cell = d2.argmin(1)  # [B, G]
    bi, gi = inside.nonzero(as_tuple=True)
    peaks = torch.zeros_like(heat, dtype=torch.bool)
    peaks[bi, gcls[bi, gi], peak_cell[bi, gi]] = True
    num = max(int(peaks.sum()), 1)
    pos = -((1 - p).pow(alpha) * p.log()) * peaks
    neg = -((1 - heat).pow(beta) * p.pow(alpha) * (1 - p).log()) * ~peaks
    cls = (pos.sum() + neg.sum()) / num
    rb, rc, rg = bi, peak_cell[bi, gi], gi  # regressed (sample, cell, GT)
    if box_radius > 0:
        d2in = torch.where(inside[:, None, :], d2, torch.full_like(d2, float("inf")))
        dmin, near_g = d2in.min(-1)  # [B, L]
        extra = (dmin < box_radius * box_radius) & ~peaks.any(1)
        eb, ec = extra.nonzero(as_tuple=True)
        rb, rc, rg = torch.cat([rb, eb]), torch.cat([rc, ec]), torch.cat([rg, near_g[eb, ec]])
    pf = box_features(dense.boxes[rb, rc], roi)
    tf = box_features(targets.agent_boxes[rb, rg].to(pf.dtype), roi)
    out = {"cls": cls, "box": (pf - tf).abs().sum(-1).mean()}
    if dense.velocity is not None:
        out["vel"] = velocity_loss(dense.velocity[bi, peak_cell[bi, gi]], targets.agent_vel[bi, gi], vel_beta)
    return out


def _last_valid(mask: Tensor) -> tuple[Tensor, Tensor]:
    """Index of the last True along the last axis ``[...]`` and whether there is any."""
    t = mask.shape[-1]
    idx = torch.where(mask, torch.arange(t, device=mask.device), -1).amax(-1)
    return idx.clamp_min(0), idx >= 0


def _wta(pred: Tensor, gt: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Winner-takes-all by final-step error. pred [..., K, T, 2], gt [..., T, 2], mask [..., T].

    Returns (winner [...], masked L1 of the winner averaged over its valid steps [...], has_future [...]).
    """
    last, has = _last_valid(mask)
    idx = last[..., None, None, None].expand(*pred.shape[:-2], 1, 2)
    end_pred = pred.gather(-2, idx).squeeze(-2)  # [..., K, 2]
    end_gt = gt.gather(-2, last[..., None, None].expand(*gt.shape[:-2], 1, 2))  # [..., 1, 2]
    winner = (end_pred - end_gt).norm(dim=-1).argmin(-1)
    best = pred.gather(-3, winner[..., None, None, None].expand(*pred.shape[:-3], 1, *pred.shape[-2:])).squeeze(-3)
    m = mask.to(pred.dtype)
    l1 = ((best - gt).abs().sum(-1) * m).sum(-1) / m.sum(-1).clamp_min(1.0)
    return winner, l1, has


def motion_loss(agents: AgentPrediction, match: tuple, targets: TargetBatch, cfg: LossConfig) -> dict:
    """Motion of matched agents: WTA L1 (winner by final-step error) + mode cross-entropy."""
    bi, pi, gi = match
    pred = agents.motion[bi, pi]  # [N, K, T, 2]
    gt, mask = targets.agent_future[bi, gi], targets.agent_future_mask[bi, gi]
    winner, l1, has = _wta(pred, gt, mask)
    n = has.sum().clamp_min(1)
    ce = F.cross_entropy(agents.motion_logits[bi, pi], winner, reduction="none")
    return {"motion_reg": cfg.motion_reg * (l1 * has).sum() / n, "motion_cls": cfg.motion_cls * (ce * has).sum() / n}


def _nearest(query: Tensor, points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """For query [B, Q, 2] and points [B, S, 2] (valid [B, S]): (distance [B, Q], index [B, Q]); inf without points."""
    if points.shape[1] == 0:
        return query.new_full(query.shape[:2], float("inf")), query.new_zeros(query.shape[:2], dtype=torch.long)
    # Explicit distances with an epsilon: cdist's gradient is NaN where a distance is exactly 0.
    d = ((query[:, :, None] - points[:, None]) ** 2).sum(-1).add(1e-9).sqrt()
    return d.masked_fill(~valid[:, None, :], float("inf")).min(-1)


def plan_loss(
    plan: PlanCandidates,
    map_pred: MapPrediction,
    agents: AgentPrediction,
    targets: TargetBatch,
    cfg: LossConfig,
    map_mask: Tensor | None = None,
) -> dict:
    """Planning losses on the GT command's modes (see module docstring). map_mask [B, M] for padded queries."""
    traj, logits = plan.for_command(targets.command)  # [B, N, T, 2], [B, N]
    b, n, t, _ = traj.shape
    fmask = targets.ego_future_mask
    winner, l1, has = _wta(traj, targets.ego_future, fmask)
    ns = has.sum().clamp_min(1)
    if cfg.plan_cls_loss == "ce":
        cls = (F.cross_entropy(logits, winner, reduction="none") * has).sum() / ns
    else:
        onehot = F.one_hot(winner, n).to(logits.dtype)
        cls = (sigmoid_focal_loss(logits, onehot, cfg.focal_alpha, cfg.focal_gamma).sum(-1) * has).sum() / ns
    out = {"plan_reg": cfg.plan_reg * (l1 * has).sum() / ns, "plan_cls": cfg.plan_cls * cls}

    step_w = fmask.to(traj.dtype)[:, None, :].expand(b, n, t)  # constrain only steps with a GT future
    denom = step_w.sum().clamp_min(1.0)
    flat = traj.reshape(b, n * t, 2)
    # Map constraints against the detached, confident predicted elements of each class.
    pts, scores = map_pred.points.detach(), map_pred.scores.detach()
    real = torch.ones_like(scores[..., 0], dtype=torch.bool) if map_mask is None else map_mask
    p = pts.shape[2]

    def confident(cls: MapClass) -> Tensor:  # [B, M*P]
        return ((scores[..., int(cls)] >= cfg.map_score_min) & real)[..., None].expand(-1, -1, p).reshape(b, -1)

    bd, _ = _nearest(flat, pts.reshape(b, -1, 2), confident(MapClass.BOUNDARY))
    bd_pen = F.relu(cfg.boundary_margin - bd).view(b, n, t)
    out["plan_boundary"] = cfg.plan_boundary * (bd_pen * step_w).sum() / denom

    # Heading of each step vs the direction of the nearest divider (ambiguous sign: 1 - |cos|).
    start = torch.zeros_like(traj[:, :, :1])
    step = traj - torch.cat([start, traj[:, :, :-1]], dim=2)  # [B, N, T, 2]
    seg = torch.cat([pts[:, :, 1:] - pts[:, :, :-1], pts[:, :, -1:] - pts[:, :, -2:-1]], dim=2).reshape(b, -1, 2)
    dd, di = _nearest(flat, pts.reshape(b, -1, 2), confident(MapClass.DIVIDER))
    lane = seg.gather(1, di[..., None].expand(-1, -1, 2)).view(b, n, t, 2)
    cos = F.cosine_similarity(step, lane, dim=-1, eps=1e-6).abs()
    use = (dd.view(b, n, t) <= cfg.direction_distance) & (step.norm(dim=-1) >= cfg.min_heading_step)
    out["plan_direction"] = cfg.plan_direction * ((1 - cos) * use * step_w).sum() / denom

    # Collision with confident agents' top-1 motion at the same step (ego-frame axis-aligned box).
    top = agents.motion_logits.detach().argmax(-1)
    mot = agents.motion.detach()
    fut = mot.gather(2, top[:, :, None, None, None].expand(-1, -1, 1, *mot.shape[-2:])).squeeze(2)[:, :, :t]  # [B, A, T, 2]
    conf = agents.logits.detach().sigmoid().amax(-1) >= cfg.agent_score_min  # [B, A]
    diff = (traj[:, :, None] - fut[:, None]).abs()  # [B, N, A, T, 2]
    lon, lat = F.relu(cfg.collision_lon - diff[..., 0]), F.relu(cfg.collision_lat - diff[..., 1])
    pen = torch.where((lon > 0) & (lat > 0), lon + lat, 0.0) * conf[:, None, :, None]
    out["plan_collision"] = cfg.plan_collision * (pen.sum(2) * step_w).sum() / denom
    return out


__all__ = ["LossConfig", "box_features", "hungarian", "detection_loss", "dense_agent_loss", "motion_loss", "plan_loss"]
