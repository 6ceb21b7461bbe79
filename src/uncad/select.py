"""UCAS: uncertainty-collision-aware selection of the ego plan (and the agent-only CAS baseline).

UCAS scores every candidate trajectory of the driving command by a collision *count* built from
three terms and keeps only the candidates with the smallest count; the planner's own score picks
among those. See ``docs/ucas.md`` for the algorithm written out, every threshold and how this
implementation differs from the authors' released code.

1. Uncertain area (``use_uncertainty``): a waypoint ``p`` lies inside a kept boundary point's
   Laplace ellipse when ``(dx/b_x)^2 + (dy/b_y)^2 <= 1``; for those pairs
   ``NLL = ln(2 b_x) + |dx|/b_x + ln(2 b_y) + |dy|/b_y``. The candidate is flagged (+1) when its
   minimum NLL is below ``nll_threshold``.
2. Boundary (``use_boundary``): one count per step whose waypoint is within
   ``boundary_distance`` of a kept boundary point, or whose segment (previous waypoint, or the
   origin for the first step, to this waypoint) crosses the boundary element nearest to it.
3. Agents (``use_agents``): one count per (agent, step) pair where the ego box and the agent's
   top-1 predicted box overlap (corner-in-box test both ways).

Added contact (``added_contact_only``, off in the reference settings). The ego box of the agent
check is the footprint enlarged by ``ego_scale``: a safety margin. A neighbour queued 0.3 m
behind a stopped ego, or a truck passing beside it, is already inside that margin before any
plan starts, so the reference check charges the *stopped* candidate one hit per step and
prefers a moving one, which may then drive into the car ahead. No plan can keep a margin that
the present already violates, and standing still cannot cause a contact that standing still
would not have. So the option compares each candidate with the counterfactual of an ego that
stands at its t = 0 pose (the origin, heading +x, the same forward offset) for the whole
horizon. For each agent and step t:

- the agent's box at t is clear of the standing ego's enlarged box: the reference test (the
  candidate's enlarged box);
- it overlaps the standing enlarged box but not the standing footprint (``ego_length`` ×
  ``ego_width``, unscaled, the footprint the CR metric uses): the margin is void for this pair
  and the candidate's footprint is tested instead;
- it overlaps the standing footprint: the contact happens whatever the ego does, so no
  candidate is charged for it.

Consequences, each tested: a candidate that stands still (its boxes are those of the standing
ego) never collides; for an agent that never comes near the standing ego nothing changes, so a
moving candidate is still vetoed by a car on its path; a candidate that drives from inside the
margin into a neighbour's footprint (into the car queued 0.3 m ahead) is still vetoed. What is
given up: a candidate is no longer rewarded for moving out of the way of an agent predicted to
drive into the standing ego (a car closing from behind); such predictions are mostly false
detections (docs/findings.md, point 4), and the collision would not be the ego's doing.

Footprint boundary test (``boundary_footprint``, off in the presets; :mod:`uncad.footprint`): a
kept boundary inside the ego footprint at a waypoint, instead of the distance and crossing tests
(``bd_dist_steps`` holds it, ``bd_cross_steps`` is all False).

Lane keeping (``lane_keep``, off in the reference settings): before the three terms, every
candidate is moved towards the centre of the lane the predicted dividers and boundaries give
(:mod:`uncad.lane_keep`); the terms then score the moved candidates.

Everything is batched over samples and candidates; nothing assumes ``B == 1`` and no input
tensor is modified. All positions are metres in the ego frame (x forward, y left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import torch

from .errors import ConfigError, ContractError
from .footprint import footprint_boundary_steps
from .lane_keep import lane_keep
from .predictions import AgentPrediction, MapPrediction, PlanCandidates
from .scene import MapClass

_CLEAR_RULES = ("never", "always", "if_agents")
# Where map points that do not count are parked (metres): far beyond any plan, still exact in float32.
_FAR = 1e7


@dataclass(frozen=True)
class UCASConfig:
    """Thresholds and switches of UCAS. Lengths in metres, NLL in nats.

    ``UCASConfig.vad()`` and ``UCASConfig.sparsedrive()`` reproduce the two settings of the
    paper's code; ``UCASConfig.cas()`` (or ``.cas(base)``) is the agent-only baseline.
    """

    use_uncertainty: bool = True
    use_boundary: bool = True
    use_agents: bool = True
    # Boundary elements are kept when their boundary score passes this threshold. VAD compares
    # the probability (p >= 0.4); SparseDrive compares the raw logit (logit >= 0.5, p > 0.6225).
    boundary_score_min: float = 0.4
    boundary_score_is_logit: bool = False
    # SparseDrive labels each element by its top class only; VAD decodes every (element, class)
    # pair, so an element whose boundary score passes counts even if another class scores higher.
    boundary_top_class_only: bool = False
    nll_threshold: float = 2.5
    boundary_distance: float = 1.65
    # VAD keeps agents with score > 0.4 (strict); SparseDrive keeps score >= 0.35.
    agent_score_min: float = 0.4
    agent_score_inclusive: bool = False
    # Agents whose current centre lies behind this x (metres, ego frame; e.g. -2.0) are left out
    # of the agent check: a predicted car closing in from behind "hits" every slow candidate, and
    # penalising those pushes selection towards faster plans although the ego is not at fault.
    # None (the reference behaviour) checks every agent.
    ignore_agents_behind: Optional[float] = None
    # Charge each candidate only for the agent contact its own motion adds to standing still
    # (module docstring, "Added contact"): an agent that would already touch the enlarged box of an ego
    # standing at its t = 0 pose is tested against the unscaled footprint instead, and one that
    # would touch the footprint itself is not counted. A stationary candidate then never collides,
    # a moving one is still vetoed by anything it drives into. False (the reference) counts every
    # overlap of the enlarged box.
    added_contact_only: bool = False
    # The boundary term as a footprint test (uncad.footprint; not in the authors' code). False
    # (the reference): waypoint-to-point distance against ``boundary_distance`` and crossings.
    boundary_footprint: bool = False
    # A track whose last position is closer than this to its start keeps its start heading.
    static_displacement: float = 0.6
    ego_length: float = 4.084
    ego_width: float = 1.85
    ego_scale: float = 1.05
    ego_forward_offset: float = 0.4
    # "If every candidate is flagged, clear all flags": VAD's code does it only on its path with
    # at least one kept agent ("if_agents"); SparseDrive never does ("never").
    clear_all_flagged: str = "if_agents"
    penalty: float = -999.0
    # Lane keeping (uncad.lane_keep, docs/ucas.md "Lane keeping"; not in the authors' code, off
    # in the presets, on in the planners' selection, uncad.selection.PLANNER_DEFAULTS): before
    # any check, every candidate's waypoints move towards the centre of the lane the predicted
    # dividers and boundaries give, by at most ``lane_keep`` metres (0 = off), the move growing to
    # full over ``lane_keep_ramp`` seconds. ``lane_keep_max_b``: with a MUE head, map points whose
    # Laplace scale b exceeds it (metres) are no lane side; None = all.
    lane_keep: float = 0.0
    lane_keep_ramp: float = 3.0
    lane_keep_max_b: Optional[float] = None

    def __post_init__(self) -> None:
        if self.clear_all_flagged not in _CLEAR_RULES:
            raise ConfigError(f"UCASConfig.clear_all_flagged: expected one of {_CLEAR_RULES}, got {self.clear_all_flagged!r}")
        for name in ("nll_threshold", "boundary_distance", "ego_length", "ego_width", "ego_scale", "static_displacement", "lane_keep"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"UCASConfig.{name}: expected a finite number >= 0, got {v!r}")
        for name in ("added_contact_only", "boundary_footprint"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"UCASConfig.{name}: expected True or False, got {getattr(self, name)!r}")
        for name in ("lane_keep_ramp",) + (() if self.lane_keep_max_b is None else ("lane_keep_max_b",)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ConfigError(f"UCASConfig.{name}: expected a finite number > 0, got {v!r}")
        if not self.penalty < 0:
            raise ConfigError(f"UCASConfig.penalty: expected a negative number, got {self.penalty!r}")

    @classmethod
    def vad(cls, **overrides) -> "UCASConfig":
        """The VAD-variant setting (the dataclass defaults)."""
        return cls(**overrides)

    @classmethod
    def sparsedrive(cls, **overrides) -> "UCASConfig":
        """The SparseDrive-variant setting."""
        values = dict(
            boundary_score_min=0.5,
            boundary_score_is_logit=True,
            boundary_top_class_only=True,
            boundary_distance=1.4,
            agent_score_min=0.35,
            agent_score_inclusive=True,
            static_displacement=0.55,
            ego_length=4.08,
            ego_width=1.73,
            ego_scale=1.2,
            clear_all_flagged="never",
        )
        values.update(overrides)
        return cls(**values)

    @classmethod
    def cas(cls, base: Optional["UCASConfig"] = None) -> "UCASConfig":
        """Agent-only collision-aware selection (the SparseDrive baseline, ablation row ID-4)."""
        return replace(base or cls.sparsedrive(), use_uncertainty=False, use_boundary=False)


@dataclass(frozen=True)
class Selection:
    """Result of :func:`select_trajectory`. B samples, N candidates, T steps.

    index            [B] long     selected candidate
    traj             [B, T, 2]    selected trajectory (metres, ego frame; moved into its lane
                                  when ``lane_keep`` is on)
    candidates       [B, N, T, 2] the candidates as the checks scored them (moved into their
                                  lane when ``lane_keep`` is on, else the input ``traj``);
                                  ``traj == candidates[b, index[b]]``
    unc_flag         [B, N] bool  uncertain-area flag as counted (after the clear-all rule)
    unc_flag_raw     [B, N] bool  flag before the clear-all rule
    unc_cleared      [B] bool     the clear-all rule fired
    min_nll          [B, N]       minimum Laplace NLL over (waypoint, point) pairs inside an
                                  ellipse; +inf where there is no such pair
    bd_dist_steps    [B, N, T] bool  waypoint within ``boundary_distance`` of a boundary point
    bd_cross_steps   [B, N, T] bool  step segment crosses the nearest boundary element
    bd_steps         [B, N, T] bool  either of the two
    bd_min_dist      [B, N]       min over steps of the distance to the nearest boundary point
                                  (metres; +inf without boundary), informative
    agent_hit_steps  [B, N, T] long  agents overlapping the ego box at each step
    agent_hits       [B, N] long  colliding (agent, step) pairs
    num_col          [B, N] long  agent_hits + unc_flag + number of bd_steps
    kept             [B, N] bool  num_col equals the sample's minimum
    rescored_logits  [B, N]       logits + penalty on every candidate not kept
    """

    index: torch.Tensor
    traj: torch.Tensor
    candidates: torch.Tensor
    unc_flag: torch.Tensor
    unc_flag_raw: torch.Tensor
    unc_cleared: torch.Tensor
    min_nll: torch.Tensor
    bd_dist_steps: torch.Tensor
    bd_cross_steps: torch.Tensor
    bd_steps: torch.Tensor
    bd_min_dist: torch.Tensor
    agent_hit_steps: torch.Tensor
    agent_hits: torch.Tensor
    num_col: torch.Tensor
    kept: torch.Tensor
    rescored_logits: torch.Tensor


def _check(name: str, t: torch.Tensor, shape: tuple) -> None:
    """Shape check where ``None`` in ``shape`` matches any size."""
    if not isinstance(t, torch.Tensor):
        raise ContractError(f"select_trajectory.{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ContractError(f"select_trajectory.{name}: expected shape {want}, got {list(t.shape)}")


def _finite(name: str, t: torch.Tensor) -> None:
    if not torch.isfinite(t).all():
        raise ContractError(f"select_trajectory.{name}: expected finite values, got NaN or inf")


def track_yaw(track: torch.Tensor, start_yaw: torch.Tensor, static_displacement: float) -> torch.Tensor:
    """Heading per step of tracks that include their start point.

    track     [..., T + 1, 2] positions; index 0 is the current position (metres)
    start_yaw [...] heading at the current time (radians)
    returns   [..., T] heading at steps 1..T: central differences (the last step a backward
              difference); a track that ends closer than ``static_displacement`` to its start,
              or a step whose difference has zero length, keeps ``start_yaw``.
    """
    nxt = torch.cat([track[..., 2:, :], track[..., -1:, :]], -2)
    prev = torch.cat([track[..., :-2, :], track[..., -2:-1, :]], -2)
    d = nxt - prev  # [..., T, 2]
    yaw = torch.atan2(d[..., 1], d[..., 0])
    start = start_yaw.unsqueeze(-1).expand_as(yaw)
    # atan2(0, 0) = 0 would point along +x of whatever frame we compute in: not a heading.
    degenerate = (d == 0).all(-1)
    static = torch.linalg.vector_norm(track[..., -1, :] - track[..., 0, :], dim=-1) < static_displacement
    return torch.where(degenerate | static.unsqueeze(-1), start, yaw)


def _corners(center: torch.Tensor, yaw: torch.Tensor, length: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Corners ``[..., 4, 2]`` of oriented boxes; all arguments broadcast (centre ``[..., 2]``)."""
    sx = center.new_tensor([0.5, -0.5, -0.5, 0.5])
    sy = center.new_tensor([0.5, 0.5, -0.5, -0.5])
    lx = length.unsqueeze(-1) * sx  # [..., 4] along the heading
    ly = width.unsqueeze(-1) * sy
    c, s = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)
    return torch.stack([c * lx - s * ly + center[..., :1], s * lx + c * ly + center[..., 1:]], -1)


def _corners_inside(
    corners: torch.Tensor, center: torch.Tensor, yaw: torch.Tensor, length: torch.Tensor, width: torch.Tensor
) -> torch.Tensor:
    """Whether any of ``corners [..., 4, 2]`` lies in the box (edges included) -> ``[...]``."""
    rel = corners - center.unsqueeze(-2)
    c, s = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)
    u = c * rel[..., 0] + s * rel[..., 1]
    v = -s * rel[..., 0] + c * rel[..., 1]
    hl, hw = (length / 2).unsqueeze(-1), (width / 2).unsqueeze(-1)
    return ((u <= hl) & (u >= -hl) & (v <= hw) & (v >= -hw)).any(-1)


def _boxes_touch(c1, yaw1, len1, wid1, c2, yaw2, len2, wid2) -> torch.Tensor:
    """Oriented boxes overlap (a corner of either inside the other, edges included) -> ``[...]``."""
    return _corners_inside(_corners(c1, yaw1, len1, wid1), c2, yaw2, len2, wid2) | _corners_inside(
        _corners(c2, yaw2, len2, wid2), c1, yaw1, len1, wid1
    )


def _segments_cross(a0: torch.Tensor, a1: torch.Tensor, b0: torch.Tensor, b1: torch.Tensor) -> torch.Tensor:
    """Segments ``a0->a1`` and ``b0->b1`` (``[..., 2]``, broadcast) meet, endpoints included.

    Parallel (zero determinant) and zero-length segments never count, as in the reference.
    """
    dx1, dy1 = a1[..., 0] - a0[..., 0], a1[..., 1] - a0[..., 1]
    dx2, dy2 = b1[..., 0] - b0[..., 0], b1[..., 1] - b0[..., 1]
    det = dx1 * dy2 - dx2 * dy1
    ok = det != 0
    safe = torch.where(ok, det, torch.ones_like(det))
    ox, oy = b0[..., 0] - a0[..., 0], b0[..., 1] - a0[..., 1]
    t1 = (ox * dy2 - oy * dx2) / safe
    t2 = (ox * dy1 - oy * dx1) / safe
    return ok & (t1 >= 0) & (t1 <= 1) & (t2 >= 0) & (t2 <= 1)


def _check_map(map_pred: MapPrediction, map_mask: Optional[torch.Tensor], B: int) -> None:
    """The map inputs every map-side step reads: points ``[B, M, P, 2]`` (finite), logits
    ``[B, M, 3]`` and the mask ``[B, M]``."""
    _check("map_pred.points", map_pred.points, (B, None, None, 2))
    _check("map_pred.logits", map_pred.logits, tuple(map_pred.points.shape[:2]) + (3,))
    if map_mask is not None:
        _check("map_mask", map_mask, tuple(map_pred.points.shape[:2]))
    _finite("map_pred.points", map_pred.points)


def _boundary_keep(map_pred: MapPrediction, map_mask: Optional[torch.Tensor], config: UCASConfig) -> torch.Tensor:
    """Which map elements are confident boundaries ``[B, M]`` bool."""
    logit = map_pred.logits[..., int(MapClass.BOUNDARY)]
    if config.boundary_score_is_logit:
        keep = logit >= config.boundary_score_min
    else:
        keep = logit.sigmoid() >= config.boundary_score_min
    if config.boundary_top_class_only:
        keep = keep & (map_pred.logits.argmax(-1) == int(MapClass.BOUNDARY))
    if map_mask is not None:
        keep = keep & map_mask
    return keep


def _compact(keep: torch.Tensor, *tensors: torch.Tensor):
    """Move each sample's kept elements to the front and drop the columns no sample keeps.

    keep [B, M] bool; tensors [B, M, ...]. Returns (keep [B, M'], *tensors [B, M', ...]) with
    M' = the largest number kept by one sample, so the dense pair tensors below only span
    elements that can matter. The stable sort keeps the original order (ties in the nearest
    element then resolve to the lowest original index, as the reference's argmin does).
    """
    m = int(keep.sum(-1).max()) if keep.numel() else 0
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :m]
    out = [keep.gather(1, order)]
    for t in tensors:
        idx = order.view(order.shape + (1,) * (t.ndim - 2)).expand(order.shape + t.shape[2:])
        out.append(t.gather(1, idx))
    return out


def _map_terms(traj, points, scale, keep, config):
    """Uncertainty and boundary terms against the kept boundary elements.

    traj [B, N, T, 2]; points [B, M, P, 2]; scale [B, M, P, 2] or None; keep [B, M] bool.
    Returns min_nll [B, N] (+inf without an inside pair), bd_dist [B, N, T], bd_cross [B, N, T],
    bd_min_dist [B, N] (+inf without boundary).
    """
    B, N, T, _ = traj.shape
    M, P = points.shape[1:3]
    inf = math.inf
    any_kept = keep.any(-1)  # [B]
    # Elements not kept are moved out of reach, so the pair distances need no mask pass.
    pts = torch.where(keep[..., None, None], points, torch.full_like(points, _FAR))
    way = traj.reshape(B, N * T, 2)
    # One fused pass over all (waypoint, point) pairs (the direct kernel, not the matmul
    # expansion, which loses precision to cancellation); distances, not squares, as the
    # reference compares. Points go point-major ([P, M]) so the min over an element's points
    # runs across contiguous rows: ten times faster than reducing a trailing axis of 20.
    dist = torch.cdist(way, pts.transpose(1, 2).reshape(B, P * M, 2), compute_mode="donot_use_mm_for_euclid_dist")
    elem_d = dist.view(B, N * T, P, M).amin(-2)  # [B, N*T, M] distance to each element
    min_nll = traj.new_full((B, N), inf)
    if config.use_uncertainty:
        # An ellipse lies inside the circle of radius max(b_x, b_y): only (waypoint, element)
        # pairs within an element's largest scale can pass the exact test, and in real maps
        # they are few. The slack absorbs rounding.
        reach = torch.maximum(scale[..., 0], scale[..., 1]).amax(-1) * (1 + 1e-6)
        reach = torch.where(keep, reach, -1.0)  # [B, M]
        b, w, m = (elem_d <= reach.unsqueeze(1)).nonzero(as_tuple=True)
        e = way[b, w].unsqueeze(1) - points[b, m]  # [K, P, 2]
        sc = scale[b, m]  # [K, P, 2]
        inside = (e.square() / sc.square()).sum(-1) <= 1  # the reference's ellipse test
        nll = (torch.log(2 * sc) + e.abs() / sc).sum(-1).masked_fill_(~inside, inf).amin(-1)
        min_nll = min_nll.view(-1).scatter_reduce(0, b * N + w // T, nll, reduce="amin").view(B, N)
    bd_dist = torch.zeros((B, N, T), dtype=torch.bool, device=traj.device)
    bd_cross = torch.zeros_like(bd_dist)
    bd_min = traj.new_full((B, N), inf)
    if config.use_boundary and P > 1 and config.boundary_footprint:
        near_d = elem_d.view(B, N, T, M).amin(-1)
        e_track = torch.cat([torch.zeros_like(traj[:, :, :1]), traj], 2)
        yaw = track_yaw(e_track, traj.new_zeros((B, N)), config.static_displacement)  # as the agent term
        bd_dist = footprint_boundary_steps(traj, yaw, points, keep, config.ego_length, config.ego_width, config.ego_forward_offset)
        bd_min = torch.where(any_kept.view(B, 1), near_d.amin(-1), inf)
    elif config.use_boundary and P > 1:
        near_d, near = elem_d.view(B, N, T, M).min(-1)  # nearest element, first index on ties
        bd_dist = (near_d <= config.boundary_distance) & any_kept.view(B, 1, 1)
        # Crossing is tested against the nearest kept element only (the reference's rule).
        inst = points[torch.arange(B, device=traj.device).view(B, 1, 1), near]  # [B, N, T, P, 2]
        start = torch.cat([torch.zeros_like(traj[:, :, :1]), traj[:, :, :-1]], 2)
        cross = _segments_cross(start.unsqueeze(3), traj.unsqueeze(3), inst[..., :-1, :], inst[..., 1:, :]).any(-1)
        bd_cross = cross & any_kept.view(B, 1, 1)
        bd_min = torch.where(any_kept.view(B, 1), near_d.amin(-1), inf)
    return min_nll, bd_dist, bd_cross, bd_min


def _agent_terms(traj, agents, agent_mask, config):
    """Agents overlapping the ego box per step ``[B, N, T]`` long, and whether any agent counts ``[B]``."""
    B, N, T, _ = traj.shape
    A = agents.boxes.shape[1]
    score = agents.logits.sigmoid().amax(-1)  # detection score = best class probability
    valid = score >= config.agent_score_min if config.agent_score_inclusive else score > config.agent_score_min
    if agent_mask is not None:
        valid = valid & agent_mask
    if config.ignore_agents_behind is not None:
        valid = valid & (agents.boxes[..., 0] >= config.ignore_agents_behind)
    if A == 0:
        return traj.new_zeros((B, N, T), dtype=torch.long), valid.any(-1)
    # Top-1 motion mode (first on ties), first T steps, absolute positions.
    boxes = agents.boxes.to(traj.dtype)
    mode = agents.motion_logits.argmax(-1)  # [B, A]
    Ta = agents.motion.shape[3]
    idx = mode.view(B, A, 1, 1, 1).expand(B, A, 1, Ta, 2)
    future = agents.motion.gather(2, idx).squeeze(2)[:, :, :T].to(traj.dtype)  # [B, A, T, 2]
    a_track = torch.cat([boxes[:, :, None, :2], future], 2)
    a_yaw = track_yaw(a_track, boxes[..., 2], config.static_displacement)  # [B, A, T]
    a_len = boxes[..., 3:4].expand(B, A, T)
    a_wid = boxes[..., 4:5].expand(B, A, T)

    e_track = torch.cat([torch.zeros_like(traj[:, :, :1]), traj], 2)
    e_yaw = track_yaw(e_track, traj.new_zeros((B, N)), config.static_displacement)  # [B, N, T]
    heading = torch.stack([torch.cos(e_yaw), torch.sin(e_yaw)], -1)
    e_center = traj + config.ego_forward_offset * heading  # box centre ahead of the waypoint

    # Two boxes can only touch when their centres are closer than the sum of their half
    # diagonals: test that densely over [B, N, A, T], then run the exact corner test on those
    # pairs only (few in real scenes). The added-contact rule may test the unscaled footprint,
    # which is the larger box when ego_scale < 1.
    grow = max(config.ego_scale, 1.0) if config.added_contact_only else config.ego_scale
    r_e = 0.5 * math.hypot(config.ego_length * grow, config.ego_width * grow)
    r_a = 0.5 * torch.hypot(a_len, a_wid)  # [B, A, T]
    gap = (e_center[:, :, None] - future[:, None]).square().sum(-1)  # [B, N, A, T]
    reach = (r_a[:, None] + r_e) * (1 + 1e-6) + 1e-6  # slack: the exact test decides edge contact
    near = (gap <= reach.square()) & valid[:, None, :, None]
    b, n, a, t = near.nonzero(as_tuple=True)
    ec, ey = e_center[b, n, t], e_yaw[b, n, t]
    ac, ay, al, aw = future[b, a, t], a_yaw[b, a, t], a_len[b, a, t], a_wid[b, a, t]
    e_len = ec.new_tensor(config.ego_length * config.ego_scale).expand_as(ey)
    e_wid = ec.new_tensor(config.ego_width * config.ego_scale).expand_as(ey)
    hit = _boxes_touch(ac, ay, al, aw, ec, ey, e_len, e_wid)
    if config.added_contact_only:
        # The standing ego (origin, heading 0) against every agent box [B, A, T], enlarged and
        # unscaled; then each near pair keeps only the contact that standing would not have.
        s_yaw = torch.zeros_like(a_yaw)
        s_center = torch.stack([torch.full_like(a_yaw, config.ego_forward_offset), s_yaw], -1)
        foot_len, foot_wid = torch.full_like(a_yaw, config.ego_length), torch.full_like(a_yaw, config.ego_width)
        s_margin = _boxes_touch(future, a_yaw, a_len, a_wid, s_center, s_yaw, foot_len * config.ego_scale, foot_wid * config.ego_scale)
        s_foot = _boxes_touch(future, a_yaw, a_len, a_wid, s_center, s_yaw, foot_len, foot_wid)
        foot = _boxes_touch(ac, ay, al, aw, ec, ey, foot_len[b, a, t], foot_wid[b, a, t])
        hit = torch.where(s_margin[b, a, t], foot, hit) & ~s_foot[b, a, t]
    steps = torch.zeros((B, N, T), dtype=torch.long, device=traj.device)
    steps.index_put_((b, n, t), hit.long(), accumulate=True)
    return steps, valid.any(-1)


# long: a 17-line docstring of the shapes, then the input checks of each UCAS term (map, agents) beside the term they guard
def select_trajectory(
    traj: torch.Tensor,
    logits: torch.Tensor,
    map_pred: Optional[MapPrediction],
    agents: Optional[AgentPrediction],
    config: UCASConfig = UCASConfig(),
    map_mask: Optional[torch.Tensor] = None,
    agent_mask: Optional[torch.Tensor] = None,
) -> Selection:
    """Select one of N candidate plans per sample by UCAS.

    traj       [B, N, T, 2] candidate waypoints at steps 1..T (metres, ego frame; the ego is at
               the origin heading +x at t = 0)
    logits     [B, N] planner scores (higher = preferred)
    map_pred   points/scale [B, M, P, 2] metres, logits [B, M, 3]; may be None when neither
               ``use_uncertainty`` nor ``use_boundary`` is set. ``scale`` is required for
               ``use_uncertainty``.
    agents     boxes [B, A, 5] (x, y, yaw, length, width), logits [B, A, C], motion
               [B, A, K, T_a >= T, 2] absolute positions, motion_logits [B, A, K]. The detection
               score is the best class probability; each agent uses its top-1 mode.
    map_mask   [B, M] bool, False for padded map elements
    agent_mask [B, A] bool, False for padded agents

    With ``config.lane_keep > 0`` the candidates are first moved into their predicted lane
    (:func:`uncad.lane_keep.lane_keep`) and every check scores the moved ones. Among the
    candidates with the smallest count the highest logit wins; equal logits go to the lowest
    index. Returns a :class:`Selection` with every per-candidate term.
    """
    _check("traj", traj, (None, None, None, 2))
    B, N, T, _ = traj.shape
    _check("logits", logits, (B, N))
    if N == 0 or T == 0:
        raise ContractError(f"select_trajectory.traj: expected at least one candidate and one step, got {list(traj.shape)}")
    _finite("traj", traj)
    _finite("logits", logits)
    dev, dt = traj.device, traj.dtype
    if config.lane_keep > 0:
        if map_pred is None:
            raise ContractError("select_trajectory.map_pred: expected a MapPrediction for lane_keep > 0, got None")
        _check_map(map_pred, map_mask, B)
        if config.lane_keep_max_b is not None:
            if map_pred.scale is None:
                raise ContractError(
                    "select_trajectory.map_pred.scale: expected Laplace scales for lane_keep_max_b, got None (a head without MUE)"
                )
            _check("map_pred.scale", map_pred.scale, tuple(map_pred.points.shape))
        traj = lane_keep(traj, map_pred, config.lane_keep, config.lane_keep_ramp, map_mask, config.lane_keep_max_b)

    unc_raw = torch.zeros((B, N), dtype=torch.bool, device=dev)
    min_nll = torch.full((B, N), math.inf, dtype=dt, device=dev)
    bd_dist = torch.zeros((B, N, T), dtype=torch.bool, device=dev)
    bd_cross = torch.zeros_like(bd_dist)
    bd_min = torch.full((B, N), math.inf, dtype=dt, device=dev)
    if config.use_uncertainty or config.use_boundary:
        if map_pred is None:
            raise ContractError(
                "select_trajectory.map_pred: expected a MapPrediction when use_uncertainty or use_boundary is set, got None"
            )
        _check_map(map_pred, map_mask, B)
        M, P = map_pred.points.shape[1:3]
        if M > 0 and P > 0:
            keep = _boundary_keep(map_pred, map_mask, config)
            scale = None
            if config.use_uncertainty:
                if map_pred.scale is None:
                    raise ContractError(
                        "select_trajectory.map_pred.scale: expected Laplace scales for use_uncertainty=True, "
                        "got None (use a config with use_uncertainty=False)"
                    )
                scale = map_pred.scale.to(dt)
                if not (scale[keep] > 0).all() or not torch.isfinite(scale[keep]).all():
                    raise ContractError("select_trajectory.map_pred.scale: expected finite scales > 0 on kept boundary elements")
            keep, points, *rest = _compact(keep, map_pred.points.to(dt), *([scale] if scale is not None else []))
            if keep.shape[1] > 0:
                min_nll, bd_dist, bd_cross, bd_min = _map_terms(traj, points, rest[0] if rest else None, keep, config)
                unc_raw = min_nll < config.nll_threshold

    agent_steps = torch.zeros((B, N, T), dtype=torch.long, device=dev)
    any_agent = torch.zeros(B, dtype=torch.bool, device=dev)
    if config.use_agents and agents is not None:
        A = agents.boxes.shape[1]
        _check("agents.boxes", agents.boxes, (B, None, 5))
        _check("agents.motion", agents.motion, (B, A, None, None, 2))
        if agents.motion.shape[3] < T:
            raise ContractError(f"select_trajectory.agents.motion: expected at least {T} future steps, got {agents.motion.shape[3]}")
        if agent_mask is not None:
            _check("agent_mask", agent_mask, (B, A))
        _finite("agents.boxes", agents.boxes)
        _finite("agents.motion", agents.motion)
        agent_steps, any_agent = _agent_terms(traj, agents, agent_mask, config)

    all_flagged = unc_raw.all(-1)
    if config.clear_all_flagged == "always":
        cleared = all_flagged
    elif config.clear_all_flagged == "if_agents":
        cleared = all_flagged & any_agent
    else:
        cleared = torch.zeros_like(all_flagged)
    unc = unc_raw & ~cleared.unsqueeze(-1)

    bd_steps = bd_dist | bd_cross
    agent_hits = agent_steps.sum(-1)
    num_col = agent_hits + unc.long() + bd_steps.long().sum(-1)
    kept = num_col == num_col.amin(-1, keepdim=True)
    rescored = logits + torch.where(kept, 0.0, config.penalty).to(logits.dtype)
    # Select among the kept candidates only: an additive penalty alone could be outweighed by a
    # logit spread above |penalty|. argmax returns the first maximum (lowest index on ties).
    index = torch.where(kept, logits, torch.full_like(logits, -math.inf)).argmax(-1)
    chosen = traj[torch.arange(B, device=dev), index]
    return Selection(
        index=index,
        traj=chosen,
        candidates=traj,
        unc_flag=unc,
        unc_flag_raw=unc_raw,
        unc_cleared=cleared,
        min_nll=min_nll,
        bd_dist_steps=bd_dist,
        bd_cross_steps=bd_cross,
        bd_steps=bd_steps,
        bd_min_dist=bd_min,
        agent_hit_steps=agent_steps,
        agent_hits=agent_hits,
        num_col=num_col,
        kept=kept,
        rescored_logits=rescored,
    )


def select_plan(
    plan: PlanCandidates,
    command: torch.Tensor,
    map_pred: Optional[MapPrediction],
    agents: Optional[AgentPrediction],
    config: UCASConfig = UCASConfig(),
    map_mask: Optional[torch.Tensor] = None,
    agent_mask: Optional[torch.Tensor] = None,
) -> Selection:
    """UCAS on the candidates of each sample's driving command ``[B]`` (0 RIGHT, 1 LEFT, 2 STRAIGHT)."""
    traj, logits = plan.for_command(command)
    return select_trajectory(traj, logits, map_pred, agents, config, map_mask=map_mask, agent_mask=agent_mask)
